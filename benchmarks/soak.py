"""Soak test of ``vmbrl3 train`` on the CPU: RSS over time, and resuming after SIGKILLs at random moments.

One ``vmbrl3 train`` process (``small`` by default, a small replay buffer so that it fills early) runs for
``--minutes`` of wall time. Its RSS (``VmRSS`` of it and its children) is sampled every ``--fine-every``
seconds (every ``--sample-every`` seconds flagged ``minute``), with the run's step and the replay fill.
At ``--kills`` seeded random moments (each after a new checkpoint since the last resume) it is killed
with SIGKILL, the run folder is checked (no corrupt file), and the run is resumed with ``--resume``: the
new process must start, continue from the checkpoint ``latest.json`` named at the kill (``config.yml``'s
``resumed`` list grows, ``from`` matches) and make progress (a newer checkpoint, ``progress.csv`` steps
increasing). At the end the process gets SIGINT and the folder is checked again. The first ``--steady-minutes``
run without a kill: the report's RSS slope (MiB/h, least squares) is over that phase's samples once the
buffer is full (the ``flat`` check), and also per segment between kills and pooled over the segments
(each restart reloads, so the pooled slope is within segments).

Run from the repository root::

    python -m benchmarks.soak --minutes 40 --steady-minutes 24 --env DMC-cheetah-run --kills 5
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import StealMeter, command_line, machine_info, subplots, write_json
from benchmarks.memory import minute_extremes, pooled_slope, slope_mib_per_h, tree_memory
from benchmarks.run_checks import (
    check_files,
    checkpoint_fill,
    checkpoint_step,
    csv_steps,
    monotonic_steps,
    resumed_list,
)

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
TOTAL_STEPS = 100_000_000  # never reached: the soak ends the run itself


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default, so that Python turns it into Ctrl-C.

    A soak started in the background by a non-interactive shell inherits SIGINT ignored (POSIX), and
    Python keeps an ignored SIGINT ignored: the final SIGINT would then never reach the run.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _r(value: float | None, digits: int = 2) -> float | None:
    return None if value is None else round(value, digits)


# ------------------------------------------------------------------------------------------ the soak


class Soak:
    """Runs, samples, kills and resumes one training run (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args, self.work = args, work
        self.log_dir = work / "runs"
        self.rng = random.Random(args.seed)
        self.duration = args.minutes * 60.0
        self.capacity = args.buffer_size  # n_envs 1: one ring of buffer_size frames
        self.samples: list[dict[str, Any]] = []
        self.segments: list[dict[str, Any]] = []
        self.kills: list[dict[str, Any]] = []
        self.run_dir: Path | None = None
        self.proc: subprocess.Popen | None = None
        self.failure: str | None = None
        # the first --steady-minutes run uninterrupted (the RSS slope); kill k then aims at a random moment in
        # the middle half of the k-th of kills+1 equal slices of the rest
        self.steady = min(args.steady_minutes * 60.0, self.duration) if args.kills else self.duration
        n, rest = args.kills + 1, self.duration - self.steady
        self.kill_targets = [self.steady + rest * (k + self.rng.uniform(0.25, 0.75)) / n for k in range(args.kills)]

    # -------------------------------------------------------------- commands

    def train_command(self) -> list[str]:
        a = self.args
        hyper = {"buffer_size": a.buffer_size, "learning_starts": a.learning_starts, "train_freq": a.train_freq,
                 "pretrain_gradient_steps": a.pretrain_gradient_steps}
        cmd = [sys.executable, "-m", "vmbrl3_sb3.app.cli", "train", "--env", a.env, "--size", a.size, "--pretrained",
               "none", "--eval-freq", "0", "--steps", str(TOTAL_STEPS), "--checkpoint-freq", str(a.checkpoint_freq),
               "--seed", str(a.seed), "--device", "cpu", "--log-dir", str(self.log_dir), "--no-progress"]
        for key, value in hyper.items():
            cmd += ["-p", f"{key}={value}"]
        for item in a.hyperparams:
            cmd += ["-p", item]
        return cmd

    def resume_command(self) -> list[str]:
        # an import-path env (tests.envs:DotEnv) is named again: a run folder's is never imported on its own
        env = ["--env", self.args.env] if ":" in self.args.env else []
        return [sys.executable, "-m", "vmbrl3_sb3.app.cli", "train", "--resume", str(self.run_dir), *env,
                "--no-progress"]

    def environment(self) -> dict[str, str]:
        env = dict(os.environ)
        env["OMP_NUM_THREADS"] = "1"
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
        return env

    def launch(self, cmd: list[str], resume_from: int | None) -> None:
        index = len(self.segments)
        log = self.work / f"segment_{index}.log"
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=self.environment(), stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True,
                                         preexec_fn=_default_sigint)
        self.segments.append({"index": index, "pid": self.proc.pid, "start_s": self.now(), "end_s": None,
                              "resume_from": resume_from, "ready_s": None if resume_from is not None else self.now(),
                              "full_s": None, "log": str(log), "command": " ".join(cmd[1:])})

    # -------------------------------------------------------------- helpers

    def now(self) -> float:
        return time.monotonic() - self.t0

    def find_run_dir(self) -> Path | None:
        if self.run_dir is None and self.log_dir.is_dir():
            found = [p.parent for p in self.log_dir.glob("*/config.yml")]
            self.run_dir = found[0] if len(found) == 1 else None
        return self.run_dir

    def known_step(self, segment: dict[str, Any]) -> tuple[int, int | None, int | None]:
        """(the newest step known, progress.csv's newest step, the newest checkpoint's step)."""
        if self.run_dir is None:
            return 0, None, None
        ckpt = checkpoint_step(self.run_dir)
        steps = csv_steps(self.run_dir) if segment["ready_s"] is not None else []  # before: the killed run's rows
        csv_step = steps[-1] if steps else None
        return max(ckpt or 0, csv_step or 0, segment["resume_from"] or 0), csv_step, ckpt

    def sample(self, minute: bool) -> None:
        segment = self.segments[-1]
        memory = tree_memory(self.proc.pid) if self.proc is not None and self.proc.poll() is None else None
        if memory is None:
            return
        step, csv_step, ckpt = self.known_step(segment)
        fill = min(step, self.capacity)
        if segment["full_s"] is None and fill >= self.capacity and segment["ready_s"] is not None:
            segment["full_s"] = self.now()
        self.samples.append({"t_s": round(self.now(), 1), "segment": segment["index"], **memory, "step": step,
                             "csv_step": csv_step, "checkpoint_step": ckpt, "replay_fill": fill,
                             "replay_full": fill >= self.capacity, "minute": minute})

    def stop_process(self, sig: int) -> int | None:
        """Send ``sig`` to the training process group; wait for it (escalating to SIGKILL); its exit code."""
        if self.proc is None:
            return None
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass
        for wait, then in ((self.args.stop_grace, signal.SIGTERM), (30, signal.SIGKILL), (30, None)):
            try:
                return self.proc.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                if then is None:
                    return None
                print(f"soak: training process did not stop; sending {signal.Signals(then).name}", file=sys.stderr)
                try:
                    os.killpg(self.proc.pid, then)
                except ProcessLookupError:
                    pass
        return None

    def end_segment(self, end: str) -> None:
        """Close the current segment: its progress check (a newer checkpoint or CSV row than it resumed from)."""
        segment = self.segments[-1]
        segment["end_s"], segment["end"] = round(self.now(), 1), end
        if self.run_dir is None:
            return
        steps, ckpt = csv_steps(self.run_dir), checkpoint_step(self.run_dir)
        base = segment["resume_from"] or 0
        segment["end_checkpoint_step"], segment["end_csv_step"] = ckpt, steps[-1] if steps else None
        segment["csv_steps_monotonic"] = monotonic_steps(steps)
        segment["progressed"] = (ckpt is not None and ckpt > base) or bool(steps and steps[-1] > base)

    def tail(self, segment: dict[str, Any], chars: int = 3000) -> str:
        try:
            return Path(segment["log"]).read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    # -------------------------------------------------------------- the loop

    def run(self) -> None:
        a = self.args
        self.t0 = time.monotonic()
        self.launch(self.train_command(), None)
        next_fine = next_minute = 0.0
        kill_at: float | None = None
        pending: dict[str, Any] | None = None  # the resume being confirmed
        while True:
            now = self.now()
            if now >= self.duration:
                break
            segment = self.segments[-1]
            if now >= next_fine:
                minute = now >= next_minute
                self.sample(minute)
                next_fine += a.fine_every
                if minute:
                    next_minute += a.sample_every
            self.find_run_dir()
            if self.proc.poll() is not None:
                self.failure = f"training process (segment {segment['index']}) exited with {self.proc.returncode}"
                segment["tail"] = self.tail(segment)
                if pending is not None:
                    pending["resume"]["started"] = False
                break
            if pending is not None and not self.confirm(pending, now):
                if now - segment["start_s"] > a.resume_timeout:
                    pending["resume"]["started"] = False
                    self.failure = f"resume {len(self.kills)} not confirmed within {a.resume_timeout} s"
                    segment["tail"] = self.tail(segment)
                    break
            elif pending is not None:
                pending = None
            done = len(self.kills)
            if pending is None and done < a.kills and now >= self.kill_targets[done] and self.run_dir is not None:
                ckpt = checkpoint_step(self.run_dir)
                base = segment["resume_from"]
                if ckpt is not None and (base is None or ckpt > base):
                    if kill_at is None:  # a random moment; later when the target came before the checkpoint
                        late = now - self.kill_targets[done] > a.fine_every
                        kill_at = now + (self.rng.uniform(0, a.fine_every * 3) if late else 0.0)
                    if now >= kill_at:
                        pending = self.kill_and_resume()
                        kill_at = None
                        continue
            time.sleep(min(1.0, max(0.05, next_fine - self.now())))

    def kill_and_resume(self) -> dict[str, Any]:
        segment = self.segments[-1]
        step_before, _, _ = self.known_step(segment)
        t = round(self.now(), 1)
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        self.end_segment("SIGKILL")
        expected = checkpoint_step(self.run_dir)
        files = check_files(self.run_dir, partial_csv_ok=True)
        before = resumed_list(self.run_dir)
        kill = {"index": len(self.kills), "t_s": t, "target_s": round(self.kill_targets[len(self.kills)], 1),
                "segment": segment["index"], "step_known_at_kill": step_before, "checkpoint_step": expected,
                "files_after_kill": files, "resumed_entries_before": len(before or [])}
        kill["resume"] = {"started": None, "from": None, "from_matches": None, "resumed_list_grew": None,
                          "temp_files_removed": None, "progressed": None}
        self.kills.append(kill)
        print(f"soak: kill {kill['index']} at {t:.0f} s (checkpoint step {expected}, files ok: {files['ok']}); "
              "resuming", file=sys.stderr)
        self.launch(self.resume_command(), expected)
        return kill

    def confirm(self, kill: dict[str, Any], now: float) -> bool:
        """Whether the resume has loaded its checkpoint (``config.yml``'s ``resumed`` grew); records the checks."""
        resumed = resumed_list(self.run_dir)
        if resumed is None or len(resumed) <= kill["resumed_entries_before"]:
            return False
        segment, resume = self.segments[-1], kill["resume"]
        segment["ready_s"] = round(now, 1)
        if (segment["resume_from"] or 0) >= self.capacity:
            segment["full_s"] = segment["ready_s"]
        resume["started"], resume["seconds_to_start"] = True, round(now - segment["start_s"], 1)
        resume["resumed_list_grew"] = len(resumed) == kill["resumed_entries_before"] + 1
        resume["from"] = int(resumed[-1].get("from", -1))
        resume["from_matches"] = resume["from"] == kill["checkpoint_step"]
        left = set(kill["files_after_kill"]["temp_files"])
        resume["temp_files_removed"] = not any((self.run_dir / p).exists() for p in left)
        print(f"soak: resume {kill['index']} started in {resume['seconds_to_start']} s from step {resume['from']}",
              file=sys.stderr)
        return True

    def finish(self) -> dict[str, Any]:
        """Stop the run (SIGINT, then SIGTERM/SIGKILL if it hangs) and check the folder."""
        exit_code = None
        if self.proc is not None and self.proc.poll() is None:
            exit_code = self.stop_process(signal.SIGINT)
            self.end_segment("SIGINT")
        elif self.proc is not None:
            exit_code = self.proc.returncode
            self.end_segment(f"exited {exit_code}")
        for kill in self.kills:  # a resume's progress is judged at the end of the segment it started
            after = next((s for s in self.segments if s["index"] == kill["segment"] + 1), None)
            if after is not None and kill["resume"]["started"]:
                kill["resume"]["progressed"] = bool(after.get("progressed"))
                kill["resume"]["csv_steps_monotonic"] = after.get("csv_steps_monotonic")
            r = kill["resume"]
            kill["passed"] = bool(kill["files_after_kill"]["ok"] and r["started"] and r["from_matches"]
                                  and r["resumed_list_grew"] and r["temp_files_removed"] and r["progressed"]
                                  and r.get("csv_steps_monotonic"))
        files = check_files(self.run_dir, partial_csv_ok=exit_code not in (0, 130)) if self.run_dir else None
        return {
            "exit_code": exit_code,
            "expected_exit_code": 130,
            "files": files,
            "checkpoint_step": checkpoint_step(self.run_dir) if self.run_dir else None,
            "replay_fill_of_checkpoint": checkpoint_fill(self.run_dir) if self.run_dir else None,
            "csv_steps_monotonic": monotonic_steps(csv_steps(self.run_dir)) if self.run_dir else None,
        }

    # -------------------------------------------------------------- the report

    def memory_report(self) -> dict[str, Any]:
        settle, used, per_segment = self.args.settle, [], []
        for segment in self.segments:
            own = [s for s in self.samples if s["segment"] == segment["index"]]
            start = None if segment["full_s"] is None or segment["ready_s"] is None else \
                max(segment["full_s"], segment["ready_s"]) + settle
            full = [s for s in own if start is not None and s["t_s"] >= start]
            used.append(full)
            slope = slope_mib_per_h(full)
            per_segment.append({
                "segment": segment["index"], "samples": len(own), "samples_after_full": len(full),
                "from_s": round(start, 1) if start is not None else None, "to_s": segment["end_s"],
                "rss_first_mib": full[0]["rss_mib"] if full else None,
                "rss_last_mib": full[-1]["rss_mib"] if full else None,
                "rss_max_mib": max((s["rss_mib"] for s in own), default=None),
                "slope_mib_per_h": None if slope is None else round(slope, 2),
            })
        pooled, se = pooled_slope(used)
        steady = [x for x in used[0] if x["t_s"] <= self.steady] if used else []
        steady_slope, steady_se = pooled_slope([steady])
        steady_low, steady_low_se = pooled_slope([minute_extremes(steady)], "rss_min")
        minutes = [minute_extremes(group) for group in used]
        low, low_se = pooled_slope(minutes, "rss_min")
        high, high_se = pooled_slope(minutes, "rss_max")
        flat = [s for group in used for s in group]
        naive = slope_mib_per_h(flat)
        median = float(np.median([s["rss_mib"] for s in flat])) if flat else None
        limit = None if median is None else self.args.flat_percent / 100 * median
        return {
            "steady_slope_mib_per_h": _r(steady_slope),
            "steady_slope_stderr_mib_per_h": _r(steady_se),
            "steady_slope_of_minute_min_mib_per_h": _r(steady_low),
            "steady_slope_of_minute_min_stderr": _r(steady_low_se),
            "steady_samples": len(steady),
            "steady_from_s": steady[0]["t_s"] if steady else None,
            "steady_to_s": steady[-1]["t_s"] if steady else None,
            "steady_note": "least-squares slope over the first, uninterrupted segment's samples from --settle s after "
            "the buffer was full to --steady-minutes (before any kill): the RSS trend the flat check judges",
            "slope_mib_per_h": _r(pooled),
            "slope_stderr_mib_per_h": _r(se),
            "slope_note": "pooled within-segment least-squares slope over all samples taken at least --settle s after "
            "the buffer was full and the process had loaded (each segment its own intercept: a restart reloads); "
            "RSS swings within an update, so also the slopes of each minute's lowest (between updates) and highest "
            "(update peaks) sample",
            "slope_of_minute_min_mib_per_h": _r(low),
            "slope_of_minute_min_stderr": _r(low_se),
            "slope_of_minute_max_mib_per_h": _r(high),
            "slope_of_minute_max_stderr": _r(high_se),
            "slope_across_segments_mib_per_h": _r(naive),
            "segments": per_segment,
            "samples_after_full": len(flat),
            "median_rss_after_full_mib": None if median is None else round(median, 1),
            "peak_rss_mib": max((s["rss_mib"] for s in self.samples), default=None),
            "peak_hwm_main_mib": max((s["hwm_main_mib"] for s in self.samples), default=None),
            "flat_limit_mib_per_h": None if limit is None else round(limit, 1),
            "flat": None if steady_slope is None or limit is None else abs(steady_slope) <= limit,
            "flat_note": f"flat: |steady slope| <= {self.args.flat_percent}% of the median RSS after full, per hour",
        }


def plot(report: dict[str, Any], path: Path) -> None:
    """RSS and step over time, one colour per segment, kills marked, the full-buffer part shaded."""
    import matplotlib

    from vmbrl3_sb3.app.plotting import save_figure

    samples, memory = report["samples"], report["memory"]
    fig, (ax, ax2) = subplots(2, 1, figsize=(7, 5), dpi=120, sharex=True, height_ratios=(3, 1.4))
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for seg in memory["segments"]:
        own = [s for s in samples if s["segment"] == seg["segment"]]
        if not own:
            continue
        c = colors[seg["segment"] % len(colors)]
        t = [s["t_s"] / 60 for s in own]
        ax.plot(t, [s["rss_mib"] for s in own], color=c, lw=1.2, label=f"segment {seg['segment']}")
        ax2.plot(t, [s["step"] for s in own], color=c, lw=1.2)
        if seg["from_s"] is not None and seg["to_s"] is not None and seg["from_s"] < seg["to_s"]:
            ax.axvspan(seg["from_s"] / 60, seg["to_s"] / 60, color=c, alpha=0.08, lw=0)
            if seg["slope_mib_per_h"] is not None:
                ax.text(seg["from_s"] / 60, seg["rss_max_mib"], f"{seg['slope_mib_per_h']:+.0f}", color=c,
                        fontsize=7, va="bottom")
    for kill in report["kills"]:
        for a in (ax, ax2):
            a.axvline(kill["t_s"] / 60, color="tab:red", ls="--", lw=0.9)
        ax.text(kill["t_s"] / 60, ax.get_ylim()[0], " kill", color="tab:red", fontsize=7, rotation=90, va="bottom")
    ax2.axhline(report["settings"]["buffer_size"], color="gray", ls=":", lw=0.8)
    ax.set_ylabel("RSS (MiB, with children)")
    ax2.set_ylabel("step")
    ax2.set_xlabel("wall time (min)")
    slope = memory["steady_slope_mib_per_h"]
    ax.set_title(f"{report['settings']['env']} {report['settings']['size']}: RSS, buffer-full slope "
                 f"{'n/a' if slope is None else f'{slope:+.1f} MiB/h'}; shaded: buffer full (slope per segment)",
                 fontsize=8)
    ax.legend(frameon=False, fontsize=7, ncol=3)
    save_figure(fig, path)


def main() -> int:
    """Run the soak; write the JSON report and its PNG; exit 0 when every check passed, 1 otherwise."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a = parser.add_argument
    a("--minutes", type=float, default=40.0, help="total wall time")
    a("--steady-minutes", type=float, default=24.0, help="uninterrupted minutes first (the RSS slope), kills after")
    a("--env", default="DMC-cheetah-run", help="env id or package.module:EnvClass (e.g. tests.envs:DotEnv)")
    a("--size", default="small", choices=("tiny", "small", "paper"))
    a("--kills", type=int, default=5, help="SIGKILLs at random moments, each followed by --resume")
    a("--out", type=Path, default=RESULTS / "soak.json", help="the JSON report (the PNG goes beside it)")
    a("--sample-every", type=float, default=60.0, help="seconds between the samples flagged 'minute'")
    a("--fine-every", type=float, default=5.0, help="seconds between all RSS samples")
    a("--seed", type=int, default=0, help="the kill moments' seed and the training seed")
    a("--buffer-size", type=int, default=2000, help="replay capacity (frames): small, so that it fills early")
    a("--learning-starts", type=int, default=500, help="random prefill steps before the first update")
    a("--train-freq", type=int, default=25, help="env steps per update (a divisor of the episode length)")
    a("--pretrain-gradient-steps", type=int, default=10, help="updates at once when training starts")
    a("--checkpoint-freq", type=int, default=500, help="env steps between checkpoints")
    a("-p", dest="hyperparams", action="append", default=[], metavar="KEY=VALUE", help="more -p for vmbrl3 train")
    a("--settle", type=float, default=60.0, help="seconds after a (re)start / buffer full left out of the slopes")
    a("--resume-timeout", type=float, default=300.0, help="seconds a resume may take to load its checkpoint")
    a("--stop-grace", type=float, default=600.0,
      help="seconds the final SIGINT may take before SIGTERM (it trains to the episode end: minutes on a CPU)")
    a("--flat-percent", type=float, default=5.0, help="'flat' when |slope| per hour is under this %% of the RSS")
    a("--work-dir", type=Path, default=None, help="where the run folder and logs go (default: a new temp folder)")
    a("--keep-run", action="store_true", help="keep the work folder even when every check passed")
    args = parser.parse_args()
    if args.kills < 0 or args.minutes <= 0:
        parser.error("--kills must be >= 0 and --minutes > 0")
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="vmbrl3-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    if (work / "runs").exists() and any((work / "runs").iterdir()):
        parser.error(f"{work / 'runs'} is not empty; give another --work-dir")
    soak = Soak(args, work)
    children = os.times()
    interrupted = False
    with StealMeter() as steal:
        wall = time.monotonic()
        try:
            soak.run()
        except KeyboardInterrupt:
            interrupted, soak.failure = True, "the soak was interrupted"
        finally:
            final = soak.finish()
        wall = time.monotonic() - wall
    times = os.times()
    child_cpu = (times.children_user - children.children_user) + (times.children_system - children.children_system)
    memory = soak.memory_report()
    kills_ok = len(soak.kills) == args.kills and all(k["passed"] for k in soak.kills)
    final_ok = bool(final["files"] and final["files"]["ok"] and final["exit_code"] == 130
                    and final["csv_steps_monotonic"])
    checks = {"no_failure": soak.failure is None, "kills_done": len(soak.kills) == args.kills,
              "kills_and_resumes_passed": kills_ok, "final_stop_and_files": final_ok,
              "rss_measured_after_full": memory["steady_slope_mib_per_h"] is not None,
              "rss_flat": bool(memory["flat"])}
    settings = {
        "env": args.env, "size": args.size, "minutes": args.minutes, "kills": args.kills, "seed": args.seed,
        "sample_every_s": args.sample_every, "fine_every_s": args.fine_every, "settle_s": args.settle,
        "buffer_size": args.buffer_size, "learning_starts": args.learning_starts, "train_freq": args.train_freq,
        "pretrain_gradient_steps": args.pretrain_gradient_steps, "checkpoint_freq": args.checkpoint_freq,
        "extra_hyperparams": args.hyperparams, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT),
        "steady_minutes": args.steady_minutes, "kill_targets_s": [round(t, 1) for t in soak.kill_targets],
        "why": "buffer_size 2000 frames (25 MB of 64x64 frames) fills early: 500 random prefill steps, 10 updates at "
        "the start (not the default 100: ~5 min at 3 s/update), then one update per 25 steps, so ~70 updates "
        "(~4-6 min at 3-5 s/update on 2 slow cores) to step 2000, plus what the kills take back; train_freq 25 "
        "divides the 500-step DMC episodes (and DotEnv's 50), so checkpoints land on episode boundaries; "
        "checkpoint_freq 500 (one per episode; a divisor of buffer_size, so the checkpoint at step 2000 marks the "
        "buffer full) gives one every ~1-2 min once training (model.zip ~60 MB + replay.npz ~25 MB: a few s), so "
        "a kill takes back ~1 min of training on average; the first steady_minutes run without a kill (the RSS "
        "slope); kill k then aims at a random moment in the middle half of the k-th of kills+1 "
        "equal slices of the rest, delayed until a new checkpoint exists since the last resume (then by a "
        "random 0-3 fine sample intervals); the step of a sample is the newest of progress.csv's (a row per 4 "
        "episodes) and latest.json's, so the buffer counts as full from the first sample that proves it",
    }
    report = {
        "benchmark": "soak",
        "command": command_line(),
        "train_command": " ".join(soak.train_command()[1:]),
        "resume_command": " ".join(soak.resume_command()[1:]) if soak.run_dir else None,
        "description": "vmbrl3 train on the CPU for --minutes: RSS (VmRSS of the process and its children) sampled, "
        "SIGKILL at --kills random moments, each followed by --resume and checks (the process starts, resumes from "
        "the checkpoint latest.json named, config.yml's resumed list grows, kill temp files removed, steps go on; "
        "every file of the run folder parses after each kill and at the end); RSS slope once the buffer is full",
        "machine": machine_info(
            packages=("torch", "numpy", "mujoco", "dm-control", "gymnasium", "stable-baselines3")
        ),
        **steal.as_dict(),
        "training_cpu_seconds": round(child_cpu, 1),  # others_cpu_fraction leaves the (waited-for) training out
        "seconds": round(wall, 1),
        "settings": settings,
        "all_passed": all(checks.values()),
        "checks": checks,
        "failure": soak.failure,
        "memory": memory,
        "kills": soak.kills,
        "segments": soak.segments,
        "final": final,
        "work_dir": str(work),
        "samples": soak.samples,
    }
    out = args.out
    write_json(out, report)
    if soak.samples:
        plot(report, out.with_suffix(".png"))
    if report["all_passed"] and not args.keep_run and args.work_dir is None:
        shutil.rmtree(work, ignore_errors=True)
        report["work_dir"] = None
        write_json(out, report)
    slope = memory["steady_slope_mib_per_h"]
    print(
        f"soak: {wall / 60:.1f} min, {len(soak.kills)}/{args.kills} kills passed: "
        f"{sum(k['passed'] for k in soak.kills)}; RSS peak {memory['peak_rss_mib']} MiB, slope after full "
        f"{slope} MiB/h (flat: {memory['flat']}); final exit {final['exit_code']}; all passed: "
        f"{report['all_passed']}; {out}" + ("" if report["work_dir"] is None else f"; run kept in {work}")
    )
    return 130 if interrupted else 0 if report["all_passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
