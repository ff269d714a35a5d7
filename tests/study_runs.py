"""Shared by the study's tests: hand-made run folders, stand-in training runs, the ledger's records."""

import json
import sys
from pathlib import Path

import numpy as np
import yaml
from tiny_train import TINY_TRAIN

import benchmarks.study.sample_efficiency as se

ROOT = Path(__file__).resolve().parent.parent
TINY = TINY_TRAIN
DOT = "tests.envs:DotEnv"


def fake_run(runs_dir: Path, env: str, variant: str, seed: int, scores: list[float], complete: bool,
             success: bool, steps: int = 4000, episodes: int = 5, returns: list[float] | None = None,
             arm: str | None = None, first_step: int = 1000) -> None:
    """A run folder as ``vmbrl3 train`` leaves it: evaluations every 1000 steps from ``first_step`` with these
    mean scores (success rates if ``success``, with ``returns`` as the returns, else returns); named by ``arm``
    when given."""
    name = f"{env}_{arm or variant}_s{seed}"
    run_dir = runs_dir / name
    (run_dir / "checkpoints").mkdir(parents=True)
    config = {"format": "vmbrl3-run-1", "env": env, "variant": variant, "seed": seed, "action_repeat": 2,
              "settings": {"env": env, "variant": variant, "seed": seed, "steps": steps}}
    (run_dir / "config.yml").write_text(yaml.safe_dump(config))
    timesteps = first_step + np.arange(len(scores)) * 1000
    arrays = {"timesteps": timesteps, "ep_lengths": np.full((len(scores), episodes), 250)}
    if success:  # round(score * episodes) of the episodes succeed
        arrays["successes"] = np.array([[k < round(s * episodes) for k in range(episodes)] for s in scores])
        arrays["results"] = np.repeat(np.asarray(returns or [0.0] * len(scores))[:, None], episodes, axis=1)
    else:
        arrays["results"] = np.repeat(np.asarray(scores, dtype=np.float64)[:, None], episodes, axis=1)
    np.savez(run_dir / "evaluations.npz", **arrays)
    done = int(timesteps[-1])
    (run_dir / "checkpoints" / "latest.json").write_text(json.dumps({"dir": f"step_{done:09d}", "num_timesteps": done}))
    if complete:
        (run_dir / "final_model.zip").write_bytes(b"")


def invocations(runs: Path) -> dict[str, int]:
    """{run: how many invocations the ledger records for it}."""
    ledger = json.loads((runs / "ledger.json").read_text())
    return {name: len(entry["invocations"]) for name, entry in ledger["runs"].items()}


FAKE = """
import fcntl, os, signal, sys, time
note_path, seconds, lock_path = sys.argv[1], float(sys.argv[2]), sys.argv[3]
def note(text):
    with open(note_path, "a") as f:
        f.write(f"{text} {time.time()}\\n")
signal.signal(signal.SIGINT, lambda signum, frame: note("SIGINT"))  # noted, then sleeps on: only SIGKILL ends it
signal.signal(signal.SIGTERM, lambda signum, frame: note("SIGTERM"))
with open(lock_path) as f:
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held = "free"
    except BlockingIOError:
        held = "held"
lock = os.path.realpath(lock_path)
inherited = any(os.path.realpath(f"/proc/self/fd/{fd}") == lock for fd in os.listdir("/proc/self/fd"))
note(f"start threads={os.environ['OMP_NUM_THREADS']} lock={held} inherited={inherited}")
time.sleep(seconds)
note("end")
"""


def stand_in_runs(monkeypatch, notes: Path, runs: Path, seconds: dict[str, float]) -> None:
    """``train_command`` replaced by a Python process that notes its start, the signals it gets and its end into
    ``notes/<variant>`` and sleeps ``seconds[variant]`` (signals do not end it)."""
    notes.mkdir()

    def command(task, variant, seed, args):
        return [sys.executable, "-c", FAKE, str(notes / variant), str(seconds[variant]), str(runs / ".study.lock")]

    monkeypatch.setattr(se, "train_command", command)


def notes_of(path: Path) -> dict[str, list[float]]:
    """{event: [time.time() of each]} of one stand-in run."""
    events: dict[str, list[float]] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            what, when = line.rsplit(" ", 1)
            events.setdefault(what, []).append(float(when))
    return events


def ledger_of(runs: Path) -> dict:
    """The runs dir's ledger."""
    return json.loads((runs / "ledger.json").read_text())
