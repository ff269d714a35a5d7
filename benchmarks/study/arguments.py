"""The sample-efficiency study's command line: its arms (``--variants``, ``--arms``, ``--arm-tasks``), its
arguments and their checks, each bad one a one-line ``parser.error`` that names the fix."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import re
from collections.abc import Sequence
from pathlib import Path

from benchmarks.study.ranking import DEFAULT_LAST
from benchmarks.study.summary import TARGET_VARIANT

BENCHMARKS = Path(__file__).resolve().parents[1]
RESULTS = BENCHMARKS / "results"
RUNS = BENCHMARKS / "runs" / "sample_efficiency"
VARIANTS = ("vmbrl3", "scratch", "naive_finetune")
ARM_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9.-]*(_[A-Za-z0-9.-]+)*")
"""An arm's name: a folder-name part (letters, digits, ``.``, ``-``, single ``_`` between them)."""
SET_BY_THE_STUDY = ("variant", "size", "pretrained")
DEFAULT_TASKS = ("DMC-cheetah-run", "MW-drawer-open")
#: Fixed levels of the main metric (the sample-efficiency issue's): return 200 on cheetah-run, success 0.5 on
#: drawer-open.
DEFAULT_LEVELS = {"DMC-cheetah-run": 200.0, "MW-drawer-open": 0.5}
DEFAULT_STEPS = 10_000
DEFAULT_EVAL_FREQ = 2_000
DEFAULT_MIN_LEFT = 15.0  # minutes: room for a small run's prefill and MAE warm-up, which write no checkpoint
DEFAULT_EVAL_EPISODES = 5


@dataclasses.dataclass(frozen=True)
class Arm:
    """One arm of the study: a variant of ``vmbrl3 train`` and the ``-p key=value`` items it adds.

    :param name: the arm's label: its runs' folders are ``<task>_<name>_s<seed>`` and the report groups by it.
    :param variant: the ``--variant`` of its runs.
    :param hyperparams: its ``-p`` items, after the study's own ``-p``.
    """

    name: str
    variant: str
    hyperparams: tuple[str, ...] = ()


def parse_arm(item: str) -> Arm:
    """``NAME=VARIANT[:key=value,...]`` -> :class:`Arm`; a ValueError says what is wrong and how to write it."""
    name, sep, rest = item.partition("=")
    variant, _, params = rest.partition(":")
    example = "e.g. --arms vmbrl3_fixed=vmbrl3:finetune_encoder=false scratch=scratch"
    if not sep or not name or not variant:
        raise ValueError(f"--arms {item!r}: expected NAME=VARIANT[:key=value,...], {example}")
    if not ARM_NAME.fullmatch(name) or re.search(r"_s\d+$", name):
        raise ValueError(f"--arms {item!r}: the name {name!r} must be letters, digits, '.', '-' and single '_' "
                         "between them, not ending in _s<digits> (it names run folders <task>_<name>_s<seed>)")
    if variant not in VARIANTS:
        nearest = difflib.get_close_matches(variant, VARIANTS, n=1)
        hint = f" (did you mean {nearest[0]}?)" if nearest else ""
        raise ValueError(f"--arms {item!r}: unknown variant {variant!r}{hint}; one of {', '.join(VARIANTS)}")
    items = tuple(p.strip() for p in params.split(",")) if params else ()
    if any(not p for p in items):
        raise ValueError(f"--arms {item!r}: an empty key=value item; separate them with single commas, {example}")
    return Arm(name, variant, items)


def study_arms(args: argparse.Namespace) -> list[Arm]:
    """The arms of the study: ``--arms``, or each of ``--variants`` as an arm of its name."""
    if args.arms is not None:
        return [parse_arm(item) for item in args.arms]
    return [Arm(variant, variant) for variant in args.variants]



def _check_tasks(parser: argparse.ArgumentParser, tasks: list[str]) -> None:
    registered = [t for t in tasks if ":" not in t]
    if not registered:
        return
    import wrappers

    valid = set(wrappers.DMC_IDS) | set(wrappers.MW_IDS)
    for task in registered:
        if task not in valid:
            nearest = difflib.get_close_matches(task, sorted(valid), n=3, cutoff=0.4)
            hint = f"; nearest: {', '.join(nearest)}" if nearest else ""
            parser.error(f"--tasks: unknown task {task!r} (DMC-<domain>-<task>, MW-<task> or "
                         f"package.module:EnvClass){hint}")


def _check_hyperparams(parser: argparse.ArgumentParser, items: list[str], arms: Sequence[Arm] = ()) -> None:
    """The study's ``-p`` items and each arm's, checked against the agent's signature; none may set what the
    study sets (variant, size, pretrained), nor an arm a key the study's ``-p`` sets."""
    if not items and not any(arm.hyperparams for arm in arms):
        return
    from vmbrl3_sb3.app.hyperparams import parse_hyperparams

    try:
        parsed = parse_hyperparams(items)
    except ValueError as err:
        parser.error(str(err))
    for key in SET_BY_THE_STUDY:
        if key in parsed:
            parser.error(f"-p {key}=...: set by --{'variants' if key == 'variant' else key} of this script")
    for arm in arms:
        try:
            own = parse_hyperparams(arm.hyperparams)
        except ValueError as err:
            parser.error(f"--arms {arm.name}: {err}")
        for key in own:
            if key in SET_BY_THE_STUDY:
                parser.error(f"--arms {arm.name}: {key}=... is set by "
                             f"{'the arm (NAME=VARIANT)' if key == 'variant' else f'--{key}'}, not by an arm's items")
            if key in parsed:
                parser.error(f"--arms {arm.name}: {key} is set for every arm by -p {key}=...; give it in one place")


def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The script's argument parser, with ``description`` (the study module's docstring) as its help text."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.study.sample_efficiency", description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    a = parser.add_argument
    a("--tasks", nargs="+", default=list(DEFAULT_TASKS), metavar="ENV_ID",
      help=f"env ids of vmbrl3 train (default: {' '.join(DEFAULT_TASKS)}; drawer-open is held out of "
      "pre-training)")
    arms = parser.add_mutually_exclusive_group()
    arms.add_argument("--variants", nargs="+", default=None, choices=VARIANTS, metavar="VARIANT",
                      help=f"from {', '.join(VARIANTS)}, each an arm of its name; the target arm (scratch) is needed "
                      "(its final score is the target) (default: all)")
    arms.add_argument("--arms", nargs="+", default=None, metavar="NAME=VARIANT[:key=value,...]",
                      help="named arms, each a variant and -p items of vmbrl3 train (YAML values, comma-separated), "
                      "its runs in <task>_<NAME>_s<seed>, e.g. --arms vmbrl3_fixed=vmbrl3:finetune_encoder=false "
                      "scratch=scratch")
    a("--arm-tasks", nargs="+", default=[], metavar="ARM=TASK[,TASK...]",
      help="run an arm on these of --tasks only (default: every task), e.g. --arm-tasks "
      "naive_finetune=DMC-cheetah-run")
    a("--target", default=TARGET_VARIANT, metavar="ARM",
      help=f"the arm whose final mean score is the target of the ratios (default {TARGET_VARIANT})")
    a("--levels", nargs="+", default=None, metavar="TASK=LEVEL",
      help="a fixed level of a task's main metric; each arm's frames to it are reported (default: "
      + " ".join(f"{task}={level:g}" for task, level in DEFAULT_LEVELS.items()) + ", for when the target arm ends "
      "near a random policy)")
    a("--rank-last", type=int, default=DEFAULT_LAST, metavar="K",
      help="rank the arms by their mean curves over the last K evaluations, per task, and sum the ranks over the "
      f"tasks (the report's ranking; benchmarks/study/ranking.py) (default {DEFAULT_LAST})")
    a("--seeds", nargs="+", type=int, default=[0, 1, 2], help="default: 0 1 2")
    a("--steps", type=int, default=DEFAULT_STEPS,
      help=f"agent steps per run (default {DEFAULT_STEPS}: 2x that in frames at action repeat 2; ~2 h a run of "
      "the small preset on 2 cores)")
    a("--eval-freq", type=int, default=DEFAULT_EVAL_FREQ,
      help=f"evaluate (and checkpoint) every E agent steps (default {DEFAULT_EVAL_FREQ})")
    a("--eval-episodes", type=int, default=DEFAULT_EVAL_EPISODES,
      help=f"episodes per evaluation (default {DEFAULT_EVAL_EPISODES})")
    a("--size", default="small", choices=("tiny", "small", "paper"), help="size preset (default small)")
    a("--pretrained", default=None, metavar="NAME|PATH",
      help="checkpoint of vmbrl3 and naive_finetune (default: the zoo's, zoo_configs/vmbrl3.yml)")
    a("-p", dest="hyperparams", action="append", default=[], metavar="KEY=VALUE", help="more -p for vmbrl3 train")
    a("--threads", type=int, default=1, help="OMP_NUM_THREADS of each run (default 1: on 2 busy cores 1 is faster)")
    a("--workers", type=int, default=1, metavar="N",
      help="train up to N runs at the same time, in plan order, each with --threads (default 1). With --workers 2 "
      "--threads 1 two runs share a 2-core machine; each run's wall time then includes the contention; the "
      "ledger's session records workers and threads")
    a("--time-limit", type=float, default=None, metavar="MINUTES",
      help="stop the running runs (each keeps its newest checkpoint) after MINUTES and start no new one; "
      "the same command again goes on")
    a("--min-left", type=float, default=DEFAULT_MIN_LEFT, metavar="MINUTES",
      help="with --time-limit, start no run with less than MINUTES of it left, once the first runs have started: "
      "its prefill and MAE warm-up would end with no checkpoint (default %(default)g; 0: start runs until the "
      "limit)")
    a("--runs-dir", default=str(RUNS),
      help="where the run folders, logs and ledger go (default %(default)s)")
    a("--out", default=str(RESULTS / "sample_efficiency.json"),
      help="the JSON report; the PNG goes beside it (default %(default)s)")
    a("--aggregate-only", action="store_true", help="train nothing: rebuild the JSON and PNG from --runs-dir")
    a("--allow-mixed-commits", action="store_true",
      help="train a task's runs even though some were trained by the code of another commit (the ledger and the "
      "report record each run's commits)")
    return parser


def parse_args(argv: list[str] | None, description: str | None = None) -> argparse.Namespace:
    """Parsed and checked arguments (``parser.error`` on bad input)."""
    parser = build_parser(description)
    args = parser.parse_args(argv)
    if args.arms is None and args.variants is None:
        args.variants = list(VARIANTS)
    try:
        arms = study_arms(args)
    except ValueError as err:
        parser.error(str(err))
    names = [arm.name for arm in arms]
    flag = "--arms" if args.arms is not None else "--variants"
    for option, values in (("--tasks", args.tasks), (flag, names), ("--seeds", args.seeds)):
        if len(set(values)) != len(values):
            parser.error(f"{option}: duplicate values in {' '.join(map(str, values))}")
    if args.target not in names:
        parser.error(f"{flag} must include {args.target}: its final score is the target of the ratio "
                     f"(--target {args.target}; the arms: {', '.join(names)})")
    args.arm_table = {arm.name: arm for arm in arms}
    items, args.arm_tasks = args.arm_tasks, {}
    for item in items:
        arm, sep, listed = item.partition("=")
        only = [task for task in listed.split(",") if task]
        if not sep or arm not in args.arm_table or not only:
            parser.error(f"--arm-tasks {item!r}: expected ARM=TASK[,TASK...] with an arm of {flag} "
                         f"({', '.join(names)}), e.g. --arm-tasks naive_finetune=DMC-cheetah-run")
        if arm == args.target:
            parser.error(f"--arm-tasks {item!r}: the target arm {arm} runs on every task (its score is the target)")
        unknown = [task for task in only if task not in args.tasks]
        if unknown or arm in args.arm_tasks:
            parser.error(f"--arm-tasks {item!r}: " + (f"{', '.join(unknown)} not in --tasks" if unknown
                                                      else f"{arm} is given twice"))
        args.arm_tasks[arm] = only
    args.level_table = dict(DEFAULT_LEVELS)
    for item in args.levels or []:
        task, _, value = item.partition("=")
        try:
            args.level_table[task] = float(value)
        except ValueError:
            parser.error(f"--levels {item!r}: expected TASK=LEVEL with a number, e.g. DMC-cheetah-run=200")
    if any(seed < 0 for seed in args.seeds):
        parser.error("--seeds must be >= 0")
    if args.steps <= 0:
        parser.error(f"--steps must be positive, got {args.steps}")
    if args.eval_freq <= 0:
        parser.error(f"--eval-freq must be positive, got {args.eval_freq} (the curves need evaluations)")
    if args.eval_freq > args.steps:
        parser.error(f"--eval-freq {args.eval_freq} is more than --steps {args.steps}: no evaluation would run")
    if args.steps % args.eval_freq:
        last, up = args.steps // args.eval_freq * args.eval_freq, -(-args.steps // args.eval_freq) * args.eval_freq
        parser.error(f"--steps {args.steps} is not a multiple of --eval-freq {args.eval_freq}: the runs' last "
                     f"evaluation would be at step {last}, before they end, so their curves and final scores would "
                     f"miss the last {args.steps - last} steps; use --steps {up} or an --eval-freq that divides it")
    if args.rank_last < 1:
        parser.error(f"--rank-last must be positive, got {args.rank_last}")
    if args.eval_episodes < 1:
        parser.error(f"--eval-episodes must be positive, got {args.eval_episodes}")
    if args.threads < 1:
        parser.error(f"--threads must be positive, got {args.threads}")
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.time_limit is not None and args.time_limit <= 0:
        parser.error(f"--time-limit must be positive minutes, got {args.time_limit}")
    if args.min_left < 0:
        parser.error(f"--min-left must be >= 0 minutes, got {args.min_left}")
    if args.aggregate_only:
        if not Path(args.runs_dir).is_dir():
            parser.error(f"--aggregate-only: --runs-dir {args.runs_dir} does not exist")
        return args
    _check_tasks(parser, args.tasks)
    _check_hyperparams(parser, args.hyperparams, arms)
    return args
