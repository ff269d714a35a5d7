"""Agents made one after another in one process: seconds to make each and the process's RSS after it.

With :func:`vmbrl3_sb3.agent.allocator.keep_freed_memory` in effect (mmap off, no trimming), an ``np.zeros``
replay buffer is served from the heap: zeroed and committed at once, and kept after the agent is freed. The
buffer's arrays come from :func:`~vmbrl3_sb3.agent.allocator.lazy_zeros` for that reason; ``--compare``
also runs the same agents with ``np.zeros`` in its place (each layout in a fresh process).

    python -m benchmarks.agents_in_one_process --agents 4 --compare
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.common import command_line, git_commit, machine_info, subplots, write_json
from benchmarks.memory import rss_bytes

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "agents_in_one_process.json"


def make_agents(n: int, np_zeros: bool, written: int) -> list[dict[str, float]]:
    """Make ``n`` agents (64x64 frames, ``tiny``, the default buffer) in turn, writing ``written`` frames of each
    buffer, freeing each before the next; per agent: seconds and RSS after it."""
    import numpy as np
    import torch

    import vmbrl3_sb3.agent.buffers as buffers
    from benchmarks.train_throughput import RandomPixels
    from vmbrl3_sb3 import VMBRL3

    torch.set_num_threads(1)
    if np_zeros:
        buffers.lazy_zeros = lambda shape, dtype: np.zeros(shape, dtype)  # type: ignore[assignment]
    rows = []
    for _ in range(n):
        start = time.perf_counter()
        model = VMBRL3(RandomPixels(), size="tiny", device="cpu", seed=0)
        model.replay_buffer.observations[0, :written] = 1
        rows.append({"seconds": round(time.perf_counter() - start, 3), "rss_gib": round(rss_bytes() / 2**30, 3),
                     "buffer_gib": round(model.replay_buffer.nbytes / 2**30, 3)})
        del model
    return rows


def _in_fresh_process(n: int, np_zeros: bool, written: int) -> list[dict[str, float]]:
    code = (f"import json; from benchmarks.agents_in_one_process import make_agents; "
            f"print(json.dumps(make_agents({n}, {np_zeros}, {written})))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    return json.loads(done.stdout.strip().splitlines()[-1])


def plot(agents: dict[str, list[dict[str, float]]], path: Path) -> None:
    """Seconds to make each agent and the RSS after it, per layout."""
    from vmbrl3_sb3.app.plotting import save_figure

    fig, (left, right) = subplots(1, 2, figsize=(7, 3), dpi=120)
    for name, rows in agents.items():
        n = range(1, len(rows) + 1)
        left.plot(n, [r["seconds"] for r in rows], "o-", label=name)
        right.plot(n, [r["rss_gib"] for r in rows], "o-", label=name)
    left.set(xlabel="agent made in the process", ylabel="seconds to make it", yscale="log")
    right.set(xlabel="agent made in the process", ylabel="process RSS after it (GiB)")
    left.legend(frameon=False, fontsize=8)
    fig.suptitle("Agents one after another in one process (default replay buffer)", fontsize=9)
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--written", type=int, default=20_000, help="frames written into each agent's buffer")
    parser.add_argument("--compare", action="store_true", help="also run them with np.zeros buffers")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    layouts = {"lazy_zeros": False, **({"np_zeros": True} if args.compare else {})}
    agents = {}
    for name, np_zeros in layouts.items():
        agents[name] = _in_fresh_process(args.agents, np_zeros, args.written)
        print(name, json.dumps(agents[name]), flush=True)
    report = {"command": command_line(), "commit": git_commit(), "machine": machine_info(),
              "agents": args.agents, "written_frames": args.written, "per_agent": agents,
              "max_seconds": {k: max(r["seconds"] for r in v[1:]) if len(v) > 1 else None for k, v in agents.items()},
              "final_rss_gib": {k: v[-1]["rss_gib"] for k, v in agents.items()}}
    write_json(args.out, report)
    plot(agents, args.out.with_suffix(".png"))
    print(f"after the first agent: at most {report['max_seconds']} s per agent; final RSS "
          f"{report['final_rss_gib']} GiB; {args.out}")
    return report


if __name__ == "__main__":
    main()
