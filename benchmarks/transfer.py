"""Transfer of the world model: does pre-training help it learn a new task before any RL is run?

For each target task a fixed dataset is collected once (Meta-world: the scripted expert with weak and with
strong Gaussian action noise; DMC: random, smoothed-random and sinusoidal actions) and split by episode
into training and held-out episodes. For each encoder, variant and seed a fresh agent's encoder and world
model are fine-tuned on the training episodes for K updates exactly as during RL
(:meth:`VMBRL3.update_world_model`: one MAE step, then eq. 6, batch 16x50), and at every K of ``--evals``
the same fixed held-out windows are predicted open-loop: ``--context`` frames filtered, then ``--horizon``
steps from the actions alone (the task-conditional prior's mode). Variants:

- ``vmbrl3``: the stack on the pre-trained checkpoint, its task-agnostic model frozen (the paper);
- ``scratch``: the same stack from random weights;
- ``naive_finetune``: one action-conditional model initialised from the pre-trained task-agnostic one.

Reported per K (mean and standard deviation over seeds): ``pixel_mse`` of the decoded predictions against
the true frames in [0, 1] (one space for every variant; ``copy_last_pixel_mse`` is the error of repeating
the last context frame), ``token_rse`` (the squared error in the model's own token space relative to the
tokens' squared norm: 1.0 is as good as predicting zeros) and ``reward_mse`` (``reward_mse_of_mean``
predicts the training mean). Each run's results are cached in ``--work``, so an interrupted study goes
on where it stopped.

Run from the repository root; the second command is the encoder ablation (the zoo has a checkpoint per
encoder, pre-trained alike), the third checks bf16 autocast against float32::

    OMP_NUM_THREADS=1 python -m benchmarks.transfer --tasks MW-drawer-open DMC-cheetah-run --seeds 0 1 2
    OMP_NUM_THREADS=1 python -m benchmarks.transfer --encoders conv_mae mae cnn --variants vmbrl3 \
        --out benchmarks/results/transfer_encoders.json
    OMP_NUM_THREADS=1 python -m benchmarks.transfer --tasks MW-drawer-open --variants vmbrl3 --autocast bf16 \
        --out benchmarks/results/transfer_bf16.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import wrappers
from benchmarks.common import StealMeter, command_line, machine_info, subplots, write_json
from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.agent.buffers import SequenceBatch, SequenceReplayBuffer
from vmbrl3_sb3.agent.world_model import VARIANTS
from vmbrl3_sb3.common.io import atomic_write_bytes
from vmbrl3_sb3.pretraining.collect import collect_dmc, collect_metaworld
from vmbrl3_sb3.pretraining.data import MANIFEST

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
METRICS = ("pixel_mse", "token_rse", "reward_mse")
#: Meta-world datasets: (folder, expert action noise std, episodes); noise 1.0 is close to random actions.
MW_SETS = (("expert_noise0.2", 0.2, 6), ("expert_noise1.0", 1.0, 6))
#: DMC dataset: (folder, scripted policy, episodes); ``mixed`` cycles random, smoothed-random and sine.
DMC_SETS = (("mixed", "mixed", 6),)


# ------------------------------------------------------------------------------------------------- data


def collect(task: str, root: Path, seed: int = 0) -> list[Path]:
    """Collect (once; reruns reuse the files) the dataset of ``task`` under ``root``; its folders."""
    folders = []
    if task.startswith("MW-"):
        for name, noise, episodes in MW_SETS:
            folder = root / task / name
            collect_metaworld(folder, tasks=[task[3:]], cameras=["corner2"], episodes_per_task=episodes,
                              noise=noise, seed=seed, progress=False)
            folders.append(folder)
    elif task.startswith("DMC-"):
        for name, policy, episodes in DMC_SETS:
            folder = root / task / name
            collect_dmc(folder, tasks=[task[4:]], episodes_per_task=episodes, policy=policy, seed=seed,
                        progress=False)
            folders.append(folder)
    else:
        raise ValueError(f"transfer tasks are DMC-* or MW-* ids, got {task!r}")
    return folders


def episodes(folders: list[Path], held_out: int) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
    """(training, held-out) episodes: the last ``held_out`` episodes of each folder are held out."""
    train, test = [], []
    for folder in folders:
        names = sorted(e["file"] for e in json.loads((folder / MANIFEST).read_text())["episodes"])
        if len(names) <= held_out:
            raise ValueError(f"{folder} has {len(names)} episodes; need more than --held-out {held_out}")
        for i, name in enumerate(names):
            with np.load(folder / name) as z:
                episode = {key: z[key] for key in ("frames", "actions", "rewards", "seed")}
            (test if i >= len(names) - held_out else train).append(episode)
    return train, test


def fill(buffer: SequenceReplayBuffer, data: list[dict[str, np.ndarray]]) -> None:
    """Add whole episodes (frames (T+1, H, W, 3), actions (T, A), rewards (T,)) as time-limited ones."""
    for episode in data:
        frames = episode["frames"].transpose(0, 3, 1, 2)
        steps = len(episode["actions"])
        for t in range(steps):
            last = t == steps - 1
            reward, done = np.array([episode["rewards"][t]]), np.array([last])
            buffer.add(frames[t][None], frames[t + 1][None], episode["actions"][t][None], reward, done,
                       [{"TimeLimit.truncated": last}])


def held_out_windows(task: str, test: list[dict[str, np.ndarray]], windows: int, length: int) -> SequenceBatch:
    """``windows`` fixed windows of ``length`` frames from the held-out episodes (seed 0: the same every run)."""
    env = wrappers.make(task)
    obs_space = gym.spaces.Box(0, 255, env.observation_space.shape[::-1], np.uint8)  # channel-first
    buffer = SequenceReplayBuffer(sum(len(e["actions"]) + 1 for e in test), obs_space, env.action_space,
                                  device="cpu", seed=0)
    env.close()
    fill(buffer, test)
    return buffer.sample(windows, length)


# ----------------------------------------------------------------------------------------------- one run


@torch.no_grad()
def evaluate(agent: VMBRL3, batch: SequenceBatch, context: int, mean_reward: float) -> dict[str, float]:
    """Open-loop errors on the held-out ``batch`` (B, context + horizon, ...)."""
    policy = agent.policy
    policy.set_training_mode(False)
    tokens = policy.encoder.features(batch.obs)
    pred_tokens, pred_rewards = policy.world_model.open_loop(tokens, batch.action, context)
    future = tokens[:, context:]
    token_rse = (pred_tokens - future).pow(2).sum() / future.pow(2).sum()
    truth = batch.obs[:, context:].float() / 255.0
    images = policy.encoder.decode(pred_tokens.flatten(0, 1)).view_as(truth)
    last = batch.obs[:, context - 1 : context].float() / 255.0
    rewards = batch.reward[:, context:]
    policy.set_training_mode(True)
    return {
        "pixel_mse": (images - truth).pow(2).mean().item(),
        "copy_last_pixel_mse": (last - truth).pow(2).mean().item(),
        "token_rse": token_rse.item(),
        "reward_mse": (pred_rewards - rewards).pow(2).mean().item(),
        "reward_mse_of_mean": (rewards - mean_reward).pow(2).mean().item(),
    }


def fine_tune(
    agent: VMBRL3, ks: list[int], batch_size: int, batch_length: int
) -> Iterator[tuple[int, dict[str, float], float]]:
    """Update ``agent``'s encoder and world model on its replay buffer up to each K of ``ks`` in turn, as during
    RL; yields (K, the last update's metrics, seconds spent updating so far)."""
    done, seconds, metrics = 0, 0.0, {}
    for k in sorted(set(ks)):
        start = time.perf_counter()
        for _ in range(k - done):
            metrics, _ = agent.update_world_model(agent.replay_buffer.sample(batch_size, batch_length))
        seconds += time.perf_counter() - start
        done = k
        yield k, metrics, seconds


def run(
    task: str,
    encoder: str,
    variant: str,
    seed: int,
    train: list[dict[str, np.ndarray]],
    held_out: SequenceBatch,
    args: argparse.Namespace,
) -> dict[str, Any]:
    """Fine-tune one fresh agent's world model on ``train``, evaluating at every K of ``args.evals``."""
    torch.manual_seed(seed)
    pretrained = None if variant == "scratch" else args.pretrained[encoder]
    frames = sum(len(e["actions"]) + 1 for e in train)
    agent = VMBRL3(task, size=args.size, encoder=encoder, variant=variant, pretrained=pretrained, seed=seed,
                   buffer_size=frames, batch_size=args.batch_size, batch_length=args.batch_length,
                   autocast=args.autocast, device="cpu")
    fill(agent.replay_buffer, train)
    mean_reward = float(np.mean(np.concatenate([e["rewards"] for e in train])))
    context = args.context
    evals, k, seconds = [], 0, 0.0
    for k, metrics, seconds in fine_tune(agent, args.evals, args.batch_size, args.batch_length):
        result = {"updates": k, "update_seconds": seconds, **evaluate(agent, held_out, context, mean_reward)}
        if k:
            result.update(train_rep_loss=metrics["rep_loss"], train_reward_loss=metrics["reward_loss"])
        evals.append(result)
        print(f"  {task} {encoder} {variant} s{seed} K={k}: "
              + " ".join(f"{m} {result[m]:.4g}" for m in METRICS), flush=True)
    agent.env.close()
    return {"task": task, "encoder": encoder, "variant": variant, "seed": seed, "pretrained": pretrained,
            "autocast": args.autocast, "evals": evals, "update_seconds": seconds / max(1, k)}


# ------------------------------------------------------------------------------------------------ report


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and standard deviation over seeds per (task, encoder, variant) and K."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["task"], r["encoder"], r["variant"]), []).append(r)
    out: dict[str, Any] = {}
    for (task, encoder, variant), group in sorted(groups.items()):
        ks = sorted({e["updates"] for r in group for e in r["evals"]})
        rows = []
        for k in ks:
            at = [e for r in group for e in r["evals"] if e["updates"] == k]
            row: dict[str, Any] = {"updates": k, "seeds": len(at)}
            for key in (*METRICS, "copy_last_pixel_mse", "reward_mse_of_mean"):
                values = [e[key] for e in at]
                row[key] = statistics.fmean(values)
                row[f"{key}_std"] = statistics.stdev(values) if len(values) > 1 else 0.0
            rows.append(row)
        out.setdefault(task, {}).setdefault(encoder, {})[variant] = {
            "seeds": sorted(r["seed"] for r in group), "curve": rows,
            "update_seconds": statistics.fmean(r["update_seconds"] for r in group),
        }
    return out


def plot(summary: dict[str, Any], path: Path) -> None:
    """One column per task, one row per metric; a line per (encoder, variant), mean +- std over seeds."""
    from vmbrl3_sb3.app.plotting import save_figure

    tasks = list(summary)
    fig, axes = subplots(len(METRICS), len(tasks), figsize=(4.2 * len(tasks), 2.8 * len(METRICS)), dpi=110,
                             squeeze=False)
    for col, task in enumerate(tasks):
        for row, metric in enumerate(METRICS):
            ax = axes[row][col]
            for encoder, variants in summary[task].items():
                for variant, result in variants.items():
                    curve = result["curve"]
                    k = np.array([c["updates"] for c in curve])
                    mean = np.array([c[metric] for c in curve])
                    std = np.array([c[f"{metric}_std"] for c in curve])
                    label = variant if len(summary[task]) == 1 else f"{encoder} {variant}"
                    ax.plot(k, mean, marker="o", ms=3, label=label)
                    ax.fill_between(k, mean - std, mean + std, alpha=0.2)
            baseline = {"pixel_mse": "copy_last_pixel_mse", "reward_mse": "reward_mse_of_mean"}.get(metric)
            if baseline:
                first = next(iter(next(iter(summary[task].values())).values()))["curve"][0]
                ax.axhline(first[baseline], color="gray", ls="--", lw=1, label=baseline.replace("_", " "))
            ax.set_title(f"{task}: {metric}", fontsize=9)
            ax.set_xlabel("world-model updates K", fontsize=8)
            ax.set_yscale("log")
            ax.legend(fontsize=7, frameon=False)
    save_figure(fig, path)


DEFAULT_PRETRAINED = ("conv_mae=metaworld-small", "mae=metaworld-small-mae", "cnn=metaworld-small-cnn")
"""Each encoder's pre-trained checkpoint in the zoo (``zoo_configs/pretrained.yml``)."""


def _pretrained_map(items: list[str]) -> dict[str, str]:
    """``["metaworld-small"]`` or ``["conv_mae=NAME", "mae=PATH"]`` -> {encoder: checkpoint}."""
    out = {}
    for item in items:
        encoder, sep, ckpt = item.partition("=")
        out.update({encoder: ckpt} if sep else {"conv_mae": item})
    return out


def main() -> None:
    """Collect, fine-tune every (task, encoder, variant, seed) not yet cached, write JSON and PNG."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a = parser.add_argument
    a("--tasks", nargs="+", default=["MW-drawer-open", "DMC-cheetah-run"], help="target env ids")
    a("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    a("--encoders", nargs="+", default=["conv_mae"], choices=("conv_mae", "mae", "cnn"))
    a("--pretrained", nargs="+", default=[],
      help="checkpoint (zoo name or path) of conv_mae, or ENCODER=CHECKPOINT items, over the zoo's "
           f"{' '.join(DEFAULT_PRETRAINED)}")
    a("--seeds", nargs="+", type=int, default=[0, 1, 2])
    a("--evals", nargs="+", type=int, default=[0, 25, 50, 100], help="K: updates at which to evaluate")
    a("--size", default="small", choices=("tiny", "small", "paper"))
    a("--batch-size", type=int, default=16)
    a("--batch-length", type=int, default=50)
    a("--context", type=int, default=5, help="frames filtered before the open-loop prediction")
    a("--horizon", type=int, default=15, help="open-loop steps")
    a("--windows", type=int, default=32, help="held-out windows (the same for every run)")
    a("--held-out", type=int, default=1, help="episodes held out per dataset folder")
    a("--work", type=Path, default=ROOT / "data" / "transfer", help="datasets and cached per-run results")
    a("--autocast", default="auto", choices=("auto", "off", "bf16"),
      help="the agent's autocast (auto: bf16 where the device multiplies it natively, else float32); off and bf16 "
           "compare the two precisions")
    a("--out", type=Path, default=RESULTS / "transfer.json", help="the JSON report (the PNG goes beside it)")
    args = parser.parse_args()
    args.pretrained = _pretrained_map([*DEFAULT_PRETRAINED, *args.pretrained])
    if min(args.evals) < 0 or args.context < 1 or args.horizon < 1:
        parser.error("--evals must be >= 0, --context and --horizon >= 1")
    missing = [e for e in args.encoders if e not in args.pretrained and set(args.variants) - {"scratch"}]
    if missing:
        parser.error(f"no --pretrained checkpoint for encoder(s) {missing}: give ENCODER=CHECKPOINT")
    setting_keys = ("size", "batch_size", "batch_length", "context", "horizon", "windows", "held_out", "evals")

    def run_settings(encoder: str) -> str:
        """Cache tag of a run: the settings and this encoder's checkpoint only (other encoders' do not matter)."""
        values = [getattr(args, k) for k in setting_keys] + [{encoder: args.pretrained.get(encoder)}]
        return f"{zlib.crc32(json.dumps(values).encode()):08x}"

    cache = args.work / "runs"
    cache.mkdir(parents=True, exist_ok=True)
    runs, start = [], time.perf_counter()
    with StealMeter() as steal:
        for task in args.tasks:
            train, test = episodes(collect(task, args.work), args.held_out)
            held_out = held_out_windows(task, test, args.windows, args.context + args.horizon)
            for encoder in args.encoders:
                for seed in args.seeds:
                    for variant in args.variants:
                        precision = "" if args.autocast == "auto" else f"_{args.autocast}"
                        key = f"{task}_{encoder}_{variant}_s{seed}_{run_settings(encoder)}{precision}.json"
                        if (cache / key).is_file():
                            runs.append(json.loads((cache / key).read_text()))
                            continue
                        result = run(task, encoder, variant, seed, train, held_out, args)
                        atomic_write_bytes(cache / key, json.dumps(result).encode())
                        runs.append(result)
    summary = summarize(runs)
    report = {
        "benchmark": "transfer",
        "command": command_line(),
        "description": __doc__.split("\n\n")[1].replace("\n", " "),
        "machine": machine_info(packages=("torch", "numpy", "mujoco", "dm-control", "metaworld")),
        **steal.as_dict(),
        "seconds": round(time.perf_counter() - start, 1),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "datasets": {"metaworld": [list(s) for s in MW_SETS], "dmc": [list(s) for s in DMC_SETS]},
        "results": summary,
        "runs": runs,
    }
    write_json(args.out, report)
    plot(summary, args.out.with_suffix(".png"))
    for task, encoders in summary.items():
        for encoder, variants in encoders.items():
            for variant, result in variants.items():
                last = result["curve"][-1]
                print(f"{task} {encoder} {variant}: K={last['updates']} "
                      + " ".join(f"{m} {last[m]:.4g}" for m in METRICS))


if __name__ == "__main__":
    main()
