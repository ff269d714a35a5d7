"""Seconds per VMBRL3 training update (MAE + world model + actor + critic) at batch 16x50, per preset.

For each preset it measures, in one run: the wall time of an update, its per-part profile
(``torch.profiler`` labels set in the agent), the model FLOPs of an update (``FlopCounterMode``:
matmuls, convolutions, attention; forward and backward), and this machine's fp32 matmul FLOP/s, giving
``flop_efficiency = FLOPs / seconds / matmul peak``. Also the per-step ``predict`` latency (batch 1).
The replay buffer holds random frames: speed does not depend on the pixels.

``--compare REV`` times the current code against the code at git revision ``REV`` (a detached worktree):
fresh processes of each alternate, per preset, and the JSON gives the ratio; the same run checks that both
codes' fixed-seed updates give the same losses and weights (:data:`SAME_TOLERANCE`).
``--shape-compare`` times the ``small`` preset against its earlier shape (8x8 patches: 64 tokens, 32x32
latents), alternating updates in one run. ``--thp-compare`` times fresh processes with PyTorch's
transparent-huge-page allocation off and on (``THP_MEM_ALLOC_ENABLE``; nothing turns it on), alternating;
``--autocast-compare`` alternates updates of one agent in float32 and under bf16 autocast (opt-in on the
CPU). ``--malloc-compare`` times fresh processes with :mod:`vmbrl3_sb3.agent.allocator` off and on (on by default:
the agent keeps freed memory, so updates stop page-faulting their activations in). ``--memory`` reports the
replay bytes per stored frame against the raw 64x64x3 frame, and the peak RSS of a ``small`` agent whose
100k-frame buffer is full, while it updates (in a fresh process, so that nothing else counts).

    OMP_NUM_THREADS=2 python -m benchmarks.train_throughput --presets tiny small paper --compare 53002e1 \
        --memory --malloc-compare small paper
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import psutil

os.environ.setdefault("OMP_NUM_THREADS", "2")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium import spaces  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from benchmarks.common import StealMeter, command_line, git_commit, machine_info, subplots, write_json  # noqa: E402
from vmbrl3_sb3 import VMBRL3, presets  # noqa: E402

PARTS = ("sample", "encoder_update", "features", "world_model_update", "task_agnostic", "task_conditional_scan",
         "behavior_update", "imagine", "actor_update", "critic_update")
GOALS = {"paper": {"flop_efficiency": 0.5}, "small": {"updates_per_s": 1.0, "predict_ms": 5.0}}


class RandomPixels(gym.Env):
    """Random 64x64 frames and a 6-dim action (cheetah's): only shapes matter for speed."""

    observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
    action_space = spaces.Box(-1.0, 1.0, (6,), np.float32)

    def __init__(self) -> None:
        self._rng = np.random.default_rng(0)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        self._t = 0
        return self._rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), {}

    def step(self, action):
        self._t += 1
        frame = self._rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
        return frame, float(self._rng.normal()), False, self._t >= 500, {}


def matmul_peak(n: int = 2048, reps: int = 10, dtype: torch.dtype = torch.float32) -> float:
    """Matmul FLOP/s (fp32 by default) of this machine with the current torch threads (best of ``reps``)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = float("inf")
    for _ in range(reps):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best


EARLIER_SMALL = dataclasses.replace(presets.PRESETS["small"], name="small_p8_z32", patch_size=8, stoch=32, classes=32)
"""The ``small`` preset before the speed work: 64 tokens per frame and 32x32 latents (265 GFLOP per update)."""


def make_agent(size: str, buffer_size: int = 2_000, steps: int = 1000) -> VMBRL3:
    """An agent whose replay buffer holds ``steps`` random steps (500-step episodes)."""
    presets.PRESETS.setdefault(EARLIER_SMALL.name, EARLIER_SMALL)
    model = VMBRL3(RandomPixels(), size=size, buffer_size=buffer_size, seed=0)
    env = RandomPixels()
    obs, _ = env.reset()
    buffer = model.replay_buffer
    chw = obs.transpose(2, 0, 1)[None]
    for _ in range(steps):
        next_obs, reward, _, truncated, _ = env.step(None)
        nxt = next_obs.transpose(2, 0, 1)[None]
        buffer.add(chw, nxt, np.zeros((1, 6), np.float32), np.array([reward]), np.array([truncated]),
                   [{"TimeLimit.truncated": truncated}])
        chw = env.reset()[0].transpose(2, 0, 1)[None] if truncated else nxt
    return model


def time_updates_at(model: VMBRL3, batch_size: int) -> float:
    """Seconds of one update at ``batch_size`` sequences."""
    start = time.perf_counter()
    model._update(batch_size)
    return time.perf_counter() - start


def time_updates(model: VMBRL3, reps: int) -> list[float]:
    return [time_updates_at(model, model.batch_size) for _ in range(reps)]


def update_costs(model: VMBRL3, reps: int) -> dict[str, list[float]]:
    """Per update: wall seconds, minor page faults and system CPU seconds (``getrusage``)."""
    costs: dict[str, list[float]] = {"seconds": [], "minor_faults": [], "system_seconds": []}
    for _ in range(reps):
        before = resource.getrusage(resource.RUSAGE_SELF)
        costs["seconds"] += time_updates(model, 1)
        after = resource.getrusage(resource.RUSAGE_SELF)
        costs["minor_faults"].append(after.ru_minflt - before.ru_minflt)
        costs["system_seconds"].append(after.ru_stime - before.ru_stime)
    return costs


def goal_entry(key: str, goal: float, value: float) -> dict[str, float | bool]:
    """A goal, the measured value and whether it is met (``*_ms`` goals are upper bounds, the rest lower)."""
    met = value <= goal if key.endswith("_ms") else value >= goal
    return {"goal": goal, "value": value, "met": met, "ratio_to_goal": value / goal}


def part_profile(model: VMBRL3) -> tuple[dict[str, float], int]:
    """Wall seconds of each labelled part in one update, and the number of PyTorch ops it issues (top level)."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model._update(model.batch_size)
    totals = {e.key: e.cpu_time_total / 1e6 for e in prof.key_averages() if e.key in PARTS}
    aten = [e for e in prof.events() if e.name.startswith("aten::")]
    ops = sum(1 for e in aten if not (e.cpu_parent and e.cpu_parent.name.startswith("aten::")))
    return {part: round(totals.get(part, 0.0), 4) for part in PARTS}, ops


def overhead_floor(model: VMBRL3, reps: int = 3) -> float:
    """Seconds of an update at batch 1x``batch_length`` (16 MAE frames): the same ops with ~1/16 of the work,
    so about the per-op cost (Python, dispatch, autograd) that more threads do not share."""
    mae_batch = model.mae_batch_size
    model.mae_batch_size = 16
    try:
        model._update(1)
        return float(np.median([time_updates_at(model, 1) for _ in range(reps)]))
    finally:
        model.mae_batch_size = mae_batch


def update_flops(model: VMBRL3) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        model._update(model.batch_size)
    return int(counter.get_total_flops())


def predict_latency(model: VMBRL3, reps: int = 200) -> float:
    obs = np.zeros((1, 3, 64, 64), np.uint8)
    state, starts = None, np.zeros(1, bool)
    for _ in range(10):
        _, state = model.predict(obs, state, starts)
    start = time.perf_counter()
    for _ in range(reps):
        _, state = model.predict(obs, state, starts)
    return (time.perf_counter() - start) / reps


def bench(size: str, reps: int) -> dict:
    model = make_agent(size)
    time_updates(model, 1)  # warm-up (allocations, first Adam steps)
    peak_before = matmul_peak()
    with StealMeter() as steal:
        costs = update_costs(model, reps)
    times = costs["seconds"]
    peak_after = matmul_peak()
    peak = max(peak_before, peak_after)
    flops = update_flops(model)
    seconds = float(np.median(times))
    profile_seconds, ops = part_profile(model)
    result = {
        "preset": size,
        "parameters": sum(p.numel() for p in model.policy.parameters()),
        "seconds_per_update": seconds,
        "seconds_per_update_all": times,
        "updates_per_s": 1.0 / seconds,
        "flops_per_update": flops,
        "achieved_flops_per_s": flops / seconds,
        "matmul_peak_flops_per_s": peak,
        "flop_efficiency": flops / seconds / peak,
        "minor_faults_per_update": float(np.mean(costs["minor_faults"])),
        "system_seconds_per_update": float(np.mean(costs["system_seconds"])),
        "profile_seconds": profile_seconds,
        "ops_per_update": ops,
        "overhead_floor_seconds": overhead_floor(model),
        "predict_ms": 1000 * predict_latency(model),
        **steal.as_dict(),
    }
    goals = {key: goal_entry(key, goal, result[key]) for key, goal in GOALS.get(size, {}).items()}
    result["goals"] = goals
    return result


def compare(sizes: tuple[str, ...], reps: int) -> dict:
    """Seconds per update of each preset in ``sizes``, their updates alternating (the host is noisy)."""
    models = {size: make_agent(size) for size in sizes}
    for model in models.values():
        time_updates(model, 1)
    times: dict[str, list[float]] = {size: [] for size in sizes}
    with StealMeter() as steal:
        for _ in range(reps):
            for size, model in models.items():
                times[size] += time_updates(model, 1)
    medians = {size: float(np.median(t)) for size, t in times.items()}
    first = sizes[0]
    return {"presets": list(sizes), "seconds_per_update": medians, "seconds_all": times,
            "speedup_of_first": {size: medians[size] / medians[first] for size in sizes},
            "presets_compared": {size: presets.PRESETS[size].to_dict() for size in sizes},
            **steal.as_dict()}


def autocast_compare(size: str, reps: int) -> dict:
    """Seconds per update of one agent with ``autocast`` "off" (float32) and "bf16", alternating updates.

    bf16 is opt-in on the CPU (``VMBRL3(..., autocast="bf16")``); where the CPU has AMX or AVX512-BF16 its
    matmuls run several times faster than float32 (``matmul_peak_bf16_flops_per_s``).
    """
    model = make_agent(size)
    modes = ("off", "bf16")
    for mode in modes:
        model.autocast = mode
        time_updates(model, 1)
    times: dict[str, list[float]] = {mode: [] for mode in modes}
    with StealMeter() as steal:
        for _ in range(reps):
            for mode in modes:
                model.autocast = mode
                times[mode] += time_updates(model, 1)
    model.autocast = "auto"
    medians = {mode: float(np.median(t)) for mode, t in times.items()}
    goal = GOALS.get(size, {}).get("updates_per_s")
    goals = {} if goal is None else {mode: goal_entry("updates_per_s", goal, 1.0 / s) for mode, s in medians.items()}
    return {"seconds_per_update": medians, "updates_per_s": {m: 1.0 / s for m, s in medians.items()}, "goals": goals,
            "speedup_bf16": medians["off"] / medians["bf16"], "seconds_all": times,
            "matmul_peak_flops_per_s": matmul_peak(), "matmul_peak_bf16_flops_per_s": matmul_peak(dtype=torch.bfloat16),
            "cpu_flags": sorted(_cpu_flags() & {"amx_bf16", "amx_tile", "avx512_bf16", "avx512f", "avx2"}),
            **steal.as_dict()}


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    return {flag for line in text.splitlines() if line.startswith("flags") for flag in line.split(":", 1)[1].split()}


ENV_COMPARES = {
    "thp": ("THP_MEM_ALLOC_ENABLE", "0", "1"),
    "malloc": ("VMBRL3_KEEP_FREED_MEMORY", "0", "1"),
}
"""``--<name>-compare``: the environment variable a fresh process gets, its "off" and "on" values."""


def env_compare(name: str, size: str, reps: int, rounds: int = 2) -> dict:
    """Seconds per update in fresh processes with ``ENV_COMPARES[name]`` off and on, alternating ``rounds`` times.

    ``thp``: PyTorch's transparent-huge-page allocation. ``malloc``: :mod:`vmbrl3_sb3.agent.allocator` (big blocks
    from the heap, never trimmed); without it each update page-faults its big activations in afresh. Each
    probe also reports its minor page faults and system CPU seconds per update.
    """
    variable, off, on = ENV_COMPARES[name]
    probes: dict[str, list[dict]] = {off: [], on: []}
    with StealMeter() as steal:
        for _ in range(rounds):
            for value in probes:
                env = {**os.environ, variable: value}
                probe = [sys.executable, "-m", "benchmarks.train_throughput", "--time-probe", size, str(reps)]
                child = subprocess.run(probe, capture_output=True, text=True, check=True, env=env,
                                       cwd=Path(__file__).parent.parent)
                probes[value].append(json.loads(child.stdout.strip().splitlines()[-1]))

    def median(value: str, key: str) -> float:
        return float(np.median([x for p in probes[value] for x in p[key]]))

    seconds = {value: median(value, "seconds") for value in probes}
    return {"variable": variable, "off": off, "on": on,
            "seconds_per_update_off": seconds[off], "seconds_per_update_on": seconds[on],
            "speedup": seconds[off] / seconds[on],
            "minor_faults_per_update": {value: median(value, "minor_faults") for value in probes},
            "system_seconds_per_update": {value: median(value, "system_seconds") for value in probes},
            "peak_rss_mib": {value: max(p["peak_rss_mib"] for p in probes[value]) for value in probes},
            "probes": probes, **steal.as_dict()}


SAME_TOLERANCE = {"metrics": 1e-3, "weights": 1e-3}
"""``--compare``: the largest relative differences between the two codes' fixed-seed runs (the metrics of the
first two updates; each weight tensor's ``||new - old|| / ||old||`` after them) that count as the same results.
Float32 rounding (a reordered sum, ``exp(x) - 1`` for ``expm1``) moves them by ~1e-6; Adam's first steps
(``m / sqrt(v)``, +-lr for any gradient) lift a weight's change to ~1e-4 at most."""

_CODE_PROBE = r"""
import json, os, sys, time
import torch
torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
import vmbrl3_sb3
from benchmarks.train_throughput import make_agent
size, reps, weights = sys.argv[1], int(sys.argv[2]), sys.argv[3]
model = make_agent(size)
metrics = [model._update(model.batch_size) for _ in range(2)]
torch.save(model.policy.state_dict(), weights)
seconds = []
for _ in range(reps):
    start = time.perf_counter()
    model._update(model.batch_size)
    seconds.append(time.perf_counter() - start)
print(json.dumps({"package": vmbrl3_sb3.__file__, "metrics": metrics, "seconds": seconds}))
"""
"""The child of ``--compare``, the same text for both codes: it uses only ``make_agent`` and ``_update``, which
the code at any compared revision has."""


def _worktree(rev: str, root: Path) -> tuple[Path, str]:
    """A detached worktree of ``rev`` (made once, under ``$TMPDIR``), and its full commit."""
    commit = subprocess.run(["git", "rev-parse", rev], cwd=root, capture_output=True, text=True,
                            check=True).stdout.strip()
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"vmbrl3-compare-{commit[:12]}"
    if not (path / ".git").exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(path), commit], cwd=root, check=True,
                       capture_output=True)
    return path, commit


def _relative(new: float, old: float) -> float:
    return abs(new - old) / max(abs(new), abs(old), 1e-8)


def _relative_norm(new: torch.Tensor, old: torch.Tensor) -> float:
    return float((new.float() - old.float()).norm() / old.float().norm().clamp_min(1e-12))


def code_compare(rev: str, size: str, reps: int, rounds: int = 3) -> dict:
    """Seconds per update of the code at ``rev`` ("baseline") and of this checkout ("current"), in fresh
    processes alternating ``rounds`` times, and how far their fixed-seed results differ."""
    root = Path(__file__).resolve().parent.parent
    base, commit = _worktree(rev, root)
    trees = {"baseline": base, "current": root}
    probes: dict[str, list[dict]] = {name: [] for name in trees}
    weights: dict[str, dict[str, torch.Tensor]] = {}
    with StealMeter() as steal:
        for index in range(rounds):
            for name, tree in trees.items():
                path = Path(os.environ.get("TMPDIR", "/tmp")) / f"vmbrl3-compare-{os.getpid()}-{name}.pt"
                child = subprocess.run([sys.executable, "-c", _CODE_PROBE, size, str(reps), str(path)],
                                       capture_output=True, text=True, check=True, cwd=tree)
                probe = json.loads(child.stdout.strip().splitlines()[-1])
                if not Path(probe["package"]).resolve().is_relative_to(tree.resolve()):
                    raise RuntimeError(f"the {name} probe imported {probe['package']}, not the code in {tree}")
                probes[name].append(probe)
                if index == 0:
                    weights[name] = torch.load(path)
                path.unlink()
    seconds = {name: float(np.median([x for p in runs for x in p["seconds"]])) for name, runs in probes.items()}
    pairs = zip(probes["current"][0]["metrics"], probes["baseline"][0]["metrics"], strict=True)
    metric_diff = max(_relative(new[key], old[key]) for new, old in pairs for key in old.keys() & new.keys())
    floats = {key: old for key, old in weights["baseline"].items() if torch.is_tensor(old) and old.is_floating_point()}
    other_shape = sorted(key for key, old in floats.items()  # a change of shape (e.g. a preset's) changes the math
                         if key not in weights["current"] or weights["current"][key].shape != old.shape)
    weight_diff = max((_relative_norm(weights["current"][key], old) for key, old in floats.items()
                       if key not in other_shape), default=0.0)
    same = {"metrics_max_relative_diff": metric_diff, "weights_max_relative_diff": weight_diff,
            "weights_of_another_shape": len(other_shape), "tolerance": SAME_TOLERANCE,
            "met": not other_shape and metric_diff <= SAME_TOLERANCE["metrics"]
            and weight_diff <= SAME_TOLERANCE["weights"]}
    return {"baseline_rev": rev, "baseline_commit": commit, "preset": size,
            "seconds_per_update": seconds, "speedup": seconds["baseline"] / seconds["current"],
            "same_results": same, "seconds_all": {name: [p["seconds"] for p in runs] for name, runs in probes.items()},
            **steal.as_dict()}


def time_probe(size: str, reps: int) -> dict:
    """The child of ``--*-compare``: per-update seconds, minor faults and system seconds after one warm-up."""
    model = make_agent(size)
    time_updates(model, 1)
    costs = update_costs(model, reps)
    return {**costs, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def memory_probe(size: str, frames: int) -> dict:
    """Replay bytes per frame, and the peak RSS of an agent whose ``frames``-frame buffer is full while it updates."""
    model = make_agent(size, buffer_size=frames, steps=frames)
    buffer = model.replay_buffer
    arrays = [v for v in vars(buffer).values() if isinstance(v, np.ndarray)]
    stored = sum(a.nbytes for a in arrays)
    raw = int(np.prod(buffer.obs_shape))
    time_updates(model, 3)
    return {"preset": size, "buffer_frames": frames, "replay_bytes": stored, "raw_frame_bytes": raw,
            "replay_bytes_per_frame": stored / frames, "replay_overhead": stored / frames / raw - 1,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rss_mib_after_updates": psutil.Process().memory_info().rss / 2**20}


def plot(results: list[dict], path: Path) -> None:
    from vmbrl3_sb3.app.plotting import save_figure

    fig, axes = subplots(1, len(results), figsize=(4.5 * len(results), 3.6), squeeze=False)
    for ax, res in zip(axes[0], results, strict=True):
        parts = ["encoder_update", "features", "world_model_update", "behavior_update"]
        ax.bar(parts, [res["profile_seconds"][p] for p in parts], color="tab:blue")
        ax.set_title(f"{res['preset']}: {res['seconds_per_update']:.2f} s/update, "
                     f"eff {res['flop_efficiency']:.2f}", fontsize=9)
        ax.set_ylabel("seconds")
        ax.tick_params(axis="x", rotation=30, labelsize=7)
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["tiny", "small", "paper"])
    parser.add_argument("--reps", type=int, default=5, help="timed updates per preset (paper: min(reps, 3))")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "train_throughput.json"))
    parser.add_argument("--compare", metavar="REV", help="this code against the code at git revision REV, per "
                        "preset of --presets: fresh processes alternating, and whether their results are the same")
    parser.add_argument("--compare-only", action="store_true", help="skip the per-preset profiles")
    parser.add_argument("--rounds", type=int, default=3, help="--compare: fresh processes of each code per preset")
    parser.add_argument("--shape-compare", action="store_true", help="small against its earlier shape, interleaved")
    parser.add_argument("--memory", action="store_true", help="replay bytes per frame; peak RSS, 100k-frame buffer")
    parser.add_argument("--thp-compare", nargs="*", metavar="PRESET", help="THP allocation off vs on (processes)")
    parser.add_argument("--autocast-compare", nargs="*", metavar="PRESET",
                        help="float32 vs bf16 autocast, alternating updates of one agent")
    parser.add_argument("--malloc-compare", nargs="*", metavar="PRESET",
                        help="vmbrl3_sb3.agent.allocator off vs on (fresh processes)")
    parser.add_argument("--memory-probe", nargs=2, metavar=("PRESET", "FRAMES"), help=argparse.SUPPRESS)
    parser.add_argument("--time-probe", nargs=2, metavar=("PRESET", "REPS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    if args.memory_probe:  # the child of --memory: print one JSON line
        print(json.dumps(memory_probe(args.memory_probe[0], int(args.memory_probe[1]))))
        return
    if args.time_probe:  # the child of --thp-compare / --malloc-compare
        print(json.dumps(time_probe(args.time_probe[0], int(args.time_probe[1]))))
        return
    report: dict = {"command": command_line(), "commit": git_commit(), "machine": machine_info(), "batch": [16, 50]}
    if args.autocast_compare is not None:
        report["autocast_compare"] = {size: autocast_compare(size, min(args.reps, 3) if size == "paper" else args.reps)
                                      for size in args.autocast_compare or ["small"]}
        print(f"autocast_compare: {({k: v['seconds_per_update'] for k, v in report['autocast_compare'].items()})}",
              flush=True)
    if args.compare:
        report["compare"] = {}
        for size in args.presets:
            result = code_compare(args.compare, size, min(args.reps, 3) if size == "paper" else args.reps, args.rounds)
            report["compare"][size] = result
            print(f"compare {size} against {args.compare}: {result['seconds_per_update']}, "
                  f"speedup {result['speedup']:.2f}x, same results {result['same_results']}", flush=True)
    if args.shape_compare:
        report["shape_compare"] = compare(("small", EARLIER_SMALL.name), args.reps)
        print(f"shape_compare: {report['shape_compare']['seconds_per_update']}", flush=True)
    for name in ENV_COMPARES:
        sizes = getattr(args, f"{name}_compare")
        if sizes is not None:
            reps = {size: min(args.reps, 3) if size == "paper" else args.reps for size in sizes or ["small"]}
            report[f"{name}_compare"] = {size: env_compare(name, size, n) for size, n in reps.items()}
            summary = {size: (round(r["seconds_per_update_off"], 3), round(r["seconds_per_update_on"], 3))
                       for size, r in report[f"{name}_compare"].items()}
            print(f"{name}_compare (off, on): {summary}", flush=True)
    if args.memory:
        probe = [sys.executable, "-m", "benchmarks.train_throughput", "--memory-probe", "small", "100000"]
        child = subprocess.run(probe, capture_output=True, text=True, check=True, cwd=Path(__file__).parent.parent)
        report["memory"] = json.loads(child.stdout.strip().splitlines()[-1])
        print(f"memory: {report['memory']}", flush=True)
    results = []
    for size in [] if args.compare_only else args.presets:
        res = bench(size, min(args.reps, 3) if size == "paper" else args.reps)
        print(f"{size}: {res['seconds_per_update']:.3f} s/update, {res['flops_per_update'] / 1e9:.1f} GFLOP, "
              f"efficiency {res['flop_efficiency']:.2f}, predict {res['predict_ms']:.2f} ms, "
              f"profile {res['profile_seconds']}", flush=True)
        results.append(res)
    out = Path(args.out)
    write_json(out, {**report, "results": results})
    if results:
        plot(results, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
