"""Screening of the stage-3 choices: what each representation knows of the physical state after K updates.

For each target task a fixed downstream dataset is used (Meta-world: the transfer benchmark's scripted
experts with weak and strong action noise; DMC: random actions), split by episode. The
physical state of every frame (``info["state"]``) is recovered by replaying each episode's actions from
its seed. For each setting and seed a fresh agent (``--size``, ``small`` by default) is fine-tuned for K
updates on the training episodes as during RL (:meth:`VMBRL3.update_world_model`, batch 16x50; the
behavior is not trained: it changes none of the representations), then on the held-out episodes:

- ``r2_<part>_<representation>``: held-out R^2 of a ridge regression from each representation (the MAE
  tokens, the embedding, the task-agnostic state (h_tf, z_tf), the task-conditional state (h, z)) to each
  part of the state (``positions``, ``velocities``; Meta-world's velocities are the change of its 18
  position numbers over one step), fitted on frames of the training episodes;
- ``reward_mse`` of the open-loop prediction (5 frames filtered, 15 predicted from the actions) against
  ``reward_mse_of_mean`` (predicting the training mean), and ``token_rse``;
- ``token_drift``: relative L2 change of the held-out frames' tokens since the start of fine-tuning.

Settings, each one change from ``default`` (today's VMBRL3 on the zoo's checkpoint, its MAE warm-up shortened to
``--warmup`` updates in every setting that warms up; not their product):
``finetune_task_agnostic``, ``train_embedding``, ``encoder_fixed``, ``no_encoder_warmup``, ``intrinsic_bonus``,
``scratch``, plus one row per extra checkpoint given with ``--checkpoints NAME=PATH`` (e.g. the stage-2
KL settings). Each run is cached in ``--work``, so an interrupted screening goes on where it stopped::

    OMP_NUM_THREADS=1 python -m benchmarks.probe --tasks DMC-cheetah-run MW-drawer-open --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

import wrappers
from benchmarks.common import StealMeter, command_line, git_commit, machine_info, subplots, write_json
from benchmarks.transfer import collect, episodes, evaluate, fill, fine_tune, held_out_windows
from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.common.io import atomic_write_bytes
from vmbrl3_sb3.pretraining.collect import collect_dmc

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
ZOO = "zoo"  # --pretrained: the zoo's checkpoint of each task, as `VMBRL3(task)` loads
#: Each setting's VMBRL3 arguments over the default's (``--warmup`` sets the length of every warm-up).
SETTINGS: dict[str, dict[str, Any]] = {
    "default": {},
    "finetune_task_agnostic": {"freeze_pretrained": False},
    "train_embedding": {"train_embedding": True},
    "encoder_fixed": {"finetune_encoder": False},
    "no_encoder_warmup": {"encoder_warmup_steps": 0, "encoder_lr_warmup": 0},
    "intrinsic_bonus": {"intrinsic_beta": 0.1},
    "scratch": {"variant": "scratch", "pretrained": None},
}
REPRESENTATIONS = ("tokens", "embed", "task_agnostic", "task_conditional")
RIDGE_ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3)


# ------------------------------------------------------------------------------------------------ states


def state_parts(task: str, states: np.ndarray) -> dict[str, np.ndarray]:
    """The probe's targets from ``info["state"]`` (T, S): positions and velocities where the task's layout is
    known (DMC cheetah: 8 positions then 9 velocities, its torso pitch, which winds up over flips, as its sine
    and cosine; Meta-world: 18 position numbers, then the previous step's), else the whole state."""
    if task.startswith("MW-"):
        return {"positions": states[:, :18], "velocities": states[:, :18] - states[:, 18:36]}
    if task == "DMC-cheetah-run":
        pitch = states[:, 1:2]
        positions = np.concatenate([states[:, :1], np.sin(pitch), np.cos(pitch), states[:, 2:8]], 1)
        return {"positions": positions, "velocities": states[:, 8:17]}
    return {"state": states}


def replay_states(task: str, episode: dict[str, np.ndarray]) -> np.ndarray:
    """``info["state"]`` of each frame (T + 1, S), by replaying the episode's actions from its seed; a
    ValueError when the replayed frames are not the recorded ones (the states would not be theirs)."""
    env = wrappers.make(task)
    try:
        obs, info = env.reset(seed=int(episode["seed"]))
        states, frames = [info["state"]], [obs]
        for action in episode["actions"]:
            obs, _, _, _, info = env.step(action)
            states.append(info["state"])
            frames.append(obs)
    finally:
        env.close()
    error = np.abs(np.stack(frames).astype(np.float32) - episode["frames"].astype(np.float32)).mean()
    if error > 2.0:
        raise ValueError(f"replaying {task} from seed {int(episode['seed'])} gave other frames (mean abs error "
                         f"{error:.1f}): the env's settings differ from the collection's")
    return np.stack(states).astype(np.float64)


# ------------------------------------------------------------------------------------------------ probes


@torch.no_grad()
def representations(agent: VMBRL3, episode: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each representation of every frame of one episode, filtered from its start: {name: (T + 1, F)}."""
    policy = agent.policy
    policy.set_training_mode(False)
    frames = torch.as_tensor(episode["frames"].transpose(0, 3, 1, 2))
    tokens = torch.cat([policy.encoder.features(chunk) for chunk in frames.split(256)])
    prev = torch.zeros(1, len(frames), episode["actions"].shape[-1])
    prev[0, 1:] = torch.as_tensor(episode["actions"])
    obs = policy.world_model.observe(tokens[None], prev, frozen=True)
    out = {"tokens": tokens.flatten(1), "embed": obs.embed[0], "task_conditional": obs.states.feat()[0]}
    if obs.task_agnostic_states is not None:
        out["task_agnostic"] = obs.task_agnostic_states.feat()[0]
    policy.set_training_mode(True)
    return {k: v.float().numpy() for k, v in out.items()}


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray) -> float:
    """Held-out R^2 of a ridge regression on standardised inputs, its penalty picked from :data:`RIDGE_ALPHAS`
    on the last fifth of the training frames. The target's dims (those that vary) are standardised with the
    training statistics and pooled: 1 - (sum of squared errors) / (sum of squares about the held-out mean),
    so a dim that barely moves in the held-out episodes cannot dominate."""
    keep = y_train.std(0) > 1e-6
    y_train, y_test = y_train[:, keep], y_test[:, keep]
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    y_mu, y_sd = y_train.mean(0), y_train.std(0)
    xs, xt = (x_train - mu) / sd, (x_test - mu) / sd
    ys = (y_train - y_mu) / y_sd

    def fit(x: np.ndarray, y: np.ndarray, alpha: float) -> np.ndarray:
        x1 = np.concatenate([x, np.ones((len(x), 1))], 1)
        gram = x1.T @ x1 + alpha * len(x) * np.eye(x1.shape[1])
        return np.linalg.solve(gram, x1.T @ y)

    def predict(w: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x, np.ones((len(x), 1))], 1) @ w

    cut = int(0.8 * len(xs))
    errors = [np.mean((predict(fit(xs[:cut], ys[:cut], a), xs[cut:]) - ys[cut:]) ** 2) for a in RIDGE_ALPHAS]
    w = fit(xs, ys, RIDGE_ALPHAS[int(np.argmin(errors))])
    pred, truth = predict(w, xt), (y_test - y_mu) / y_sd
    return float(1 - ((pred - truth) ** 2).sum() / max(((truth - truth.mean(0)) ** 2).sum(), 1e-12))


def probe(agent: VMBRL3, task: str, train: list[dict], test: list[dict]) -> dict[str, float]:
    """``r2_<part>_<representation>`` of every representation and state part."""
    reps_train = [representations(agent, e) for e in train]
    reps_test = [representations(agent, e) for e in test]
    parts_train = [state_parts(task, e["states"]) for e in train]
    parts_test = [state_parts(task, e["states"]) for e in test]
    out = {}
    for name in reps_train[0]:
        x_train = np.concatenate([r[name] for r in reps_train])
        x_test = np.concatenate([r[name] for r in reps_test])
        for part in parts_train[0]:
            y_train = np.concatenate([p[part] for p in parts_train])
            y_test = np.concatenate([p[part] for p in parts_test])
            out[f"r2_{part}_{name}"] = ridge_r2(x_train, y_train, x_test, y_test)
    return out


# ----------------------------------------------------------------------------------------------- one run


def run(task: str, setting: str, seed: int, data: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Fine-tune one fresh agent with ``setting`` for the largest K of ``--evals``, probing at each K."""
    torch.manual_seed(seed)
    overrides = {"encoder_warmup_steps": args.warmup, "encoder_lr_warmup": args.warmup // 2,
                 **SETTINGS.get(setting, {})}
    if setting in args.checkpoints:
        overrides["pretrained"] = args.checkpoints[setting]
    kwargs = {**({} if args.pretrained == ZOO else {"pretrained": args.pretrained}), **overrides}
    frames = sum(len(e["actions"]) + 1 for e in data["train"])
    agent = VMBRL3(task, size=args.size, seed=seed, buffer_size=frames, batch_size=args.batch_size,
                   batch_length=args.batch_length, device="cpu", **kwargs)
    fill(agent.replay_buffer, data["train"])
    mean_reward = float(np.mean(np.concatenate([e["rewards"] for e in data["train"]])))
    reference = representations(agent, data["test"][0])["tokens"]
    warm_up_seconds = 0.0
    if agent.encoder_warmup_steps:
        start = time.perf_counter()
        agent.warm_up_encoder()
        warm_up_seconds = time.perf_counter() - start
    evals, k, seconds = [], 0, 0.0
    for k, metrics, seconds in fine_tune(agent, args.evals, args.batch_size, args.batch_length):
        tokens = representations(agent, data["test"][0])["tokens"]
        result = {
            "updates": k,
            "update_seconds": seconds,
            **probe(agent, task, data["probe_train"], data["test"]),
            **evaluate(agent, data["windows"], args.context, mean_reward),
            "token_drift": float(np.linalg.norm(tokens - reference) / np.linalg.norm(reference)),
        }
        if k:
            result.update({f"train_{m}": metrics[m] for m in ("rep_loss", "reward_loss", "kl") if m in metrics})
        evals.append(result)
        shown = [f"r2_{p}_{r}" for p in ("positions", "velocities", "state") for r in REPRESENTATIONS]
        print(f"  {task} {setting} s{seed} K={k}: "
              + " ".join(f"{m[3:]} {result[m]:.2f}" for m in shown if m in result)
              + f" reward_mse {result['reward_mse']:.3g} drift {result['token_drift']:.3f}", flush=True)
    agent.env.close()
    return {"task": task, "setting": setting, "seed": seed, "arguments": {k: str(v) for k, v in kwargs.items()},
            "evals": evals, "update_seconds": seconds / max(1, k), "warm_up_seconds": warm_up_seconds}


def datasets(task: str, root: Path) -> list[Path]:
    """The task's dataset folders: the transfer benchmark's for Meta-world; for DMC, uniformly random actions
    (smoothed ones flip the cheetah over, into states that one held-out episode cannot be probed on fairly)."""
    if not task.startswith("DMC-"):
        return collect(task, root)
    folder = root / task / "random"
    collect_dmc(folder, tasks=[task[4:]], episodes_per_task=6, policy="random", seed=0, progress=False)
    return [folder]


def load_data(task: str, args: argparse.Namespace) -> dict[str, Any]:
    """The task's training and held-out episodes (with their states), probe subset and open-loop windows."""
    train, test = episodes(datasets(task, args.work), args.held_out)
    for episode in (*train, *test):
        episode["states"] = replay_states(task, episode)
    picks = np.random.default_rng(0).permutation(len(train))[: args.probe_episodes]
    return {"train": train, "test": test, "probe_train": [train[i] for i in sorted(picks)],
            "windows": held_out_windows(task, test, args.windows, args.context + 15)}


# ------------------------------------------------------------------------------------------------ report


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and standard deviation over seeds of every metric per (task, setting) and K."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["task"], r["setting"]), []).append(r)
    out: dict[str, Any] = {}
    for (task, setting), group in groups.items():
        rows = []
        for k in sorted({e["updates"] for r in group for e in r["evals"]}):
            at = [e for r in group for e in r["evals"] if e["updates"] == k]
            row: dict[str, Any] = {"updates": k, "seeds": len(at)}
            for key in sorted(set.intersection(*(set(e) for e in at)) - {"updates"}):
                values = [e[key] for e in at]
                row[key] = statistics.fmean(values)
                row[f"{key}_std"] = statistics.stdev(values) if len(values) > 1 else 0.0
            rows.append(row)
        out.setdefault(task, {})[setting] = {"seeds": sorted(r["seed"] for r in group), "curve": rows,
                                             "update_seconds": statistics.fmean(r["update_seconds"] for r in group)}
    return out


def plot(summary: dict[str, Any], path: Path) -> None:
    """Per task, the last K's held-out R^2 of each state part from each representation, a bar per setting
    (mean +- std over seeds), and the reward error and token drift."""
    from vmbrl3_sb3.app.plotting import save_figure

    tasks = list(summary)
    parts = sorted({k.split("_")[1] for t in tasks for s in summary[t].values() for k in s["curve"][-1]
                    if k.startswith("r2_") and not k.endswith("_std")})
    cols = len(parts) + 1
    fig, axes = subplots(len(tasks), cols, figsize=(4.6 * cols, 3.4 * len(tasks)), dpi=110, squeeze=False)
    for row, task in enumerate(tasks):
        settings = list(summary[task])
        width = 0.8 / len(settings)
        for col, part in enumerate(parts):
            ax = axes[row][col]
            for i, setting in enumerate(settings):
                last = summary[task][setting]["curve"][-1]
                keys = [f"r2_{part}_{r}" for r in REPRESENTATIONS]
                xs = [j + i * width for j, key in enumerate(keys) if key in last]
                ax.bar(xs, [last[k] for k in keys if k in last], width, yerr=[last[f"{k}_std"] for k in keys
                       if k in last], label=setting, capsize=2)
            ax.set_xticks([j + 0.4 - width / 2 for j in range(len(REPRESENTATIONS))], REPRESENTATIONS, fontsize=7)
            ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.0)
            k = summary[task][settings[0]]["curve"][-1]["updates"]
            ax.set_title(f"{task}: R^2 of {part} after K={k}", fontsize=9)
            if col == 0:
                ax.legend(fontsize=6, frameon=False, ncol=2)
        ax = axes[row][-1]
        for i, setting in enumerate(settings):
            last = summary[task][setting]["curve"][-1]
            ratio = last["reward_mse"] / max(last["reward_mse_of_mean"], 1e-12)
            ax.bar([i - 0.2], [ratio], 0.4, color="tab:blue", label="reward MSE / MSE of mean" if i == 0 else None)
            ax.bar([i + 0.2], [last["token_drift"]], 0.4, color="tab:orange", label="token drift" if i == 0 else None)
        ax.set_xticks(range(len(settings)), settings, rotation=30, ha="right", fontsize=7)
        ax.set_title(f"{task}: open-loop reward error, token drift", fontsize=9)
        ax.legend(fontsize=7, frameon=False)
    save_figure(fig, path)


def _checkpoints(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or name in SETTINGS:
            raise SystemExit(f"--checkpoints takes NAME=PATH items with new names, got {item!r}")
        out[name] = path
    return out


def main() -> None:
    """Collect, probe every (task, setting, seed) not yet cached, write JSON and PNG."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a = parser.add_argument
    a("--tasks", nargs="+", default=["DMC-cheetah-run", "MW-drawer-open"], help="target env ids")
    a("--settings", nargs="+", default=list(SETTINGS), help=f"of {list(SETTINGS)} and the --checkpoints names")
    a("--checkpoints", nargs="+", default=[], help="NAME=PATH: a row per extra pre-trained checkpoint")
    a("--pretrained", default=ZOO,
      help=f"the default's checkpoint: a zoo name, a path, or {ZOO} (the zoo's for each task: zoo_configs/vmbrl3.yml)")
    a("--size", default="small", choices=("tiny", "small", "paper"), help="size preset of the agents")
    a("--seeds", nargs="+", type=int, default=[0, 1, 2])
    a("--evals", nargs="+", type=int, default=[0, 100], help="K: updates at which to probe")
    a("--warmup", type=int, default=200, help="MAE-only updates of the warm-up (learning rate ramped over half), "
      "in place of the default's 1000")
    a("--batch-size", type=int, default=16)
    a("--batch-length", type=int, default=50)
    a("--context", type=int, default=5, help="frames filtered before the open-loop reward prediction")
    a("--windows", type=int, default=32, help="held-out open-loop windows (the same for every run)")
    a("--held-out", type=int, default=2, help="episodes held out per dataset folder")
    a("--probe-episodes", type=int, default=8, help="training episodes the ridge probes are fitted on (at most)")
    a("--work", type=Path, default=ROOT / "data" / "transfer", help="datasets (shared with benchmarks.transfer) "
      "and the cached runs")
    a("--out", type=Path, default=RESULTS / "probe.json", help="the JSON report (the PNG goes beside it)")
    a("--cached-only", action="store_true", help="run nothing: report the runs already cached in --work")
    args = parser.parse_args()
    args.checkpoints = _checkpoints(args.checkpoints)
    unknown = set(args.settings) - set(SETTINGS) - set(args.checkpoints)
    if unknown:
        parser.error(f"unknown --settings {sorted(unknown)}")
    args.settings = [*args.settings, *(c for c in args.checkpoints if c not in args.settings)]
    tag_keys = ("pretrained", "size", "batch_size", "batch_length", "context", "windows", "held_out", "probe_episodes",
                "evals", "warmup")
    cache = args.work / "probe_runs"
    cache.mkdir(parents=True, exist_ok=True)
    runs, start = [], time.perf_counter()
    with StealMeter() as steal:
        for task in args.tasks:
            data = None
            for seed in args.seeds:
                for setting in args.settings:
                    values = [getattr(args, k) for k in tag_keys] + [args.checkpoints.get(setting)]
                    key = f"{task}_{setting}_s{seed}_{zlib.crc32(json.dumps(values).encode()):08x}.json"
                    if (cache / key).is_file():
                        runs.append(json.loads((cache / key).read_text()))
                        continue
                    if args.cached_only:
                        continue
                    data = data or load_data(task, args)
                    result = {**run(task, setting, seed, data, args), "commit": git_commit()}
                    atomic_write_bytes(cache / key, json.dumps(result).encode())
                    runs.append(result)
    if not runs:
        parser.error(f"no probe runs in {cache} for these settings")
    summary = summarize(runs)
    write_json(args.out, {
        "benchmark": "probe",
        "command": command_line(),
        "description": __doc__.split("\n\n")[1].replace("\n", " "),
        "machine": machine_info(packages=("torch", "numpy", "mujoco", "dm-control", "metaworld")),
        "commit": git_commit(),
        **steal.as_dict(),
        "seconds": round(time.perf_counter() - start, 1),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "setting_arguments": SETTINGS,
        "results": summary,
        "runs": runs,
    })
    plot(summary, args.out.with_suffix(".png"))
    for task, settings in summary.items():
        for setting, result in settings.items():
            last = result["curve"][-1]
            print(f"{task} {setting}: K={last['updates']} "
                  + " ".join(f"{k[3:]} {last[k]:.2f}" for k in sorted(last) if k.startswith("r2_")
                             and not k.endswith("_std"))
                  + f" reward_mse/mean {last['reward_mse'] / max(last['reward_mse_of_mean'], 1e-12):.2f}"
                  + f" drift {last['token_drift']:.3f}")


if __name__ == "__main__":
    main()
