"""Seconds per evaluation of ``vmbrl3 train`` (deterministic episodes of a ``small`` agent): one env stepped at a
time against ``--n-eval-envs`` envs stepped together, the policy acting for all of them in one batch.

Both layouts run the same number of episodes with the same agent (the zoo's for the env id: the stacked model on
its pre-trained checkpoint, not fine-tuned: an episode's cost does not depend on the weights), alternating,
``--rounds`` times. The JSON gives each layout's median seconds, the speedup, the resident memory an env adds (made
and reset), and both layouts' first return: env 0 is seeded alike in both, and its actions agree to float rounding
(a batch of 5 runs other matmul kernels than a batch of 1); on a chaotic task (cheetah) that rounding flips a
latent's mode or grows in the dynamics within ~100 steps, so the returns are two samples of the same evaluation
there::

    OMP_NUM_THREADS=2 python -m benchmarks.eval_throughput --env DMC-cheetah-run --episodes 10 --n-eval-envs 5 \
        --out benchmarks/results/eval_throughput.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import psutil  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv  # noqa: E402

from benchmarks.common import StealMeter, command_line, git_commit, machine_info, write_json  # noqa: E402
from vmbrl3_sb3 import VMBRL3  # noqa: E402
from vmbrl3_sb3.app.envs import make_eval_env, monitored_env  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def timed_evaluation(model: VMBRL3, env: VecEnv, episodes: int, seed: int) -> tuple[float, list[float]]:
    """Seconds of one evaluation of ``episodes`` deterministic episodes, and their returns."""
    env.seed(seed)
    start = time.perf_counter()
    returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True)
    return time.perf_counter() - start, [float(r) for r in returns]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a = parser.add_argument
    a("--env", default="DMC-cheetah-run")
    a("--size", default="small", choices=("tiny", "small", "paper"))
    a("--episodes", type=int, default=10, help="episodes per evaluation (the study's)")
    a("--n-eval-envs", type=int, default=5, help="envs stepped together in the batched layout")
    a("--rounds", type=int, default=3, help="evaluations of each layout, alternating")
    a("--out", type=Path, default=RESULTS / "eval_throughput.json")
    args = parser.parse_args(argv)
    if args.n_eval_envs < 2 or args.episodes < args.n_eval_envs:
        parser.error("--n-eval-envs must be at least 2 and at most --episodes")
    process = psutil.Process()
    model = VMBRL3.from_zoo(args.env, env=monitored_env(args.env), size=args.size, device="cpu", seed=0, verbose=0)
    layouts = {"one_env": 1, "batched": args.n_eval_envs}
    rss_before = process.memory_info().rss
    envs = {name: make_eval_env(args.env, n) for name, n in layouts.items()}
    for env in envs.values():
        env.reset()  # an env's renderer and simulation state are made here
    rss_after = process.memory_info().rss
    seconds: dict[str, list[float]] = {name: [] for name in layouts}
    returns: dict[str, list[float]] = {}
    with StealMeter() as steal:
        for _ in range(args.rounds):
            for name, env in envs.items():
                took, returns[name] = timed_evaluation(model, env, args.episodes, seed=0)
                seconds[name].append(took)
                print(f"{name} ({layouts[name]} env(s)): {took:.1f} s for {args.episodes} episodes", flush=True)
    for env in envs.values():
        env.close()
    median = {name: statistics.median(values) for name, values in seconds.items()}
    report = {
        "benchmark": "eval_throughput", "command": command_line(), "commit": git_commit(), "machine": machine_info(),
        "description": __doc__.split("\n\n")[0].replace("\n", " "),
        "env": args.env, "size": args.size, "episodes": args.episodes, "n_eval_envs": args.n_eval_envs,
        "seconds": seconds, "seconds_median": median, "speedup": median["one_env"] / median["batched"],
        "rss_mib_per_env": (rss_after - rss_before) / 2**20 / (1 + args.n_eval_envs),
        "first_episode_return": {name: values[0] for name, values in returns.items()},
        "steal_fraction": steal.fraction, "others_cpu_fraction": steal.others_fraction,
    }
    write_json(args.out, report)
    print(f"batched evaluation {report['speedup']:.2f}x faster ({median['batched']:.1f} s against "
          f"{median['one_env']:.1f} s); {args.out}")


if __name__ == "__main__":
    main()
