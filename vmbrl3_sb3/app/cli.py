"""The ``vmbrl3`` command: collect, pretrain, train, eval, plot, imagine, pack, unpack, zoo.

Only the chosen subcommand's module is imported, so ``vmbrl3 --help`` is fast. Mistakes a user can fix
(unknown env id, missing file, bad ``-p``, a model for another frame size) end with one line
``vmbrl3: error: ...`` and exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import difflib
import errno
import os
import shlex
import signal
import sys
import threading
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from vmbrl3_sb3.common.stopping import Terminated, signals_held, stop_now


class UnknownName(KeyError):
    """A name the CLI looked up and did not find (its message names the nearest ones)."""


USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError,
                                                UnknownName)
#: errnos of a place that cannot be written (vmbrl3_sb3.common.io.NOT_WRITABLE; not imported: --help stays fast).
NOT_WRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM)
ENV_HELP = ("a registered id (DMC-<domain>-<task>, MW-<task>) or any gym.Env class (or factory) by import path, "
            "package.module:EnvClass")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the examples' line breaks."""


def _examples(*lines: str) -> str:
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


def _parser(name: str, subparsers: argparse._SubParsersAction, help_: str, *examples: str) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(name, help=help_.replace("%", "%%"), description=help_, epilog=_examples(*examples),
                                   formatter_class=_Formatter)
    parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    return parser


# ------------------------------------------------------------------------------------------ train


def _add_train(p: argparse.ArgumentParser) -> None:
    from vmbrl3_sb3.app.train_config import TrainConfig as D  # the defaults the help names

    from_cfg = argparse.SUPPRESS  # only the flags given are set: a resumed run compares them with its config
    a = p.add_argument
    a("--env", default=from_cfg, help=f"the task: {ENV_HELP}")
    a("--env-kwargs", nargs="+", default=from_cfg, metavar="KEY:VALUE",
      help="arguments of the env (YAML values), e.g. --env-kwargs size:84 action_repeat:4 (as rl-zoo)")
    a("--pretrained", default=from_cfg, metavar="NAME|PATH|none",
      help="stage-1+2 checkpoint: a zoo name (vmbrl3 zoo list), a .safetensors path, or none (default: the zoo's)")
    a("--variant", default=from_cfg, choices=("vmbrl3", "scratch", "naive_finetune"), help="default: the zoo's")
    a("--size", default=from_cfg, choices=("tiny", "small", "paper"), help="size preset (default: the zoo's)")
    a("--encoder", default=from_cfg, choices=("conv_mae", "mae", "cnn"), help="encoder (default: the zoo's)")
    a("--steps", type=int, default=from_cfg, help=f"total env steps (default {D.steps})")
    a("--seed", type=int, default=from_cfg, help=f"default {D.seed}")
    a("--n-envs", type=int, default=from_cfg, help=f"parallel envs, one process each when > 1 (default {D.n_envs})")
    a("--log-dir", default=from_cfg,
      help="runs go to LOG_DIR/<env>_<variant>_s<seed>/, another run of the same flags to ..._2/, ..._3/ "
      f"(default {D.log_dir})")
    a("--run-name", default=from_cfg, metavar="NAME",
      help="the run folder's name under LOG_DIR instead of <env>_<variant>_s<seed> (a study's arm, e.g.)")
    a("--tensorboard-log", default=from_cfg, metavar="DIR",
      help="write the tensorboard events to DIR/<run folder name>/ (default: the run folder)")
    a("--eval-freq", type=int, default=from_cfg, help=f"evaluate every F env steps, 0: never (default {D.eval_freq})")
    a("--eval-episodes", type=int, default=from_cfg, help=f"episodes per evaluation (default {D.eval_episodes})")
    a("--n-eval-envs", type=int, default=from_cfg,
      help=f"evaluation envs stepped together, the policy acting for all in one batch (default {D.n_eval_envs})")
    a("--checkpoint-freq", type=int, default=from_cfg,
      help=f"write a resumable checkpoint every C env steps, 0: never (default {D.checkpoint_freq}); Ctrl-C / "
      "SIGTERM then "
      "train on to the episode end and checkpoint there (a second one stops at once)")
    a("--resume", nargs="?", const=True, default=None, metavar="RUN_DIR",
      help="continue RUN_DIR, or the run the other flags name (a new one if none), from its newest checkpoint")
    a("--device", default=from_cfg, help=f"auto (CUDA when present), cpu, cuda, ... (default {D.device})")
    a("-p", "--hyperparam", dest="hyperparams", action="append", default=from_cfg, metavar="KEY=VALUE",
      help="override an agent hyperparameter (YAML value), e.g. -p batch_size=32 -p learning_rate=1e-4")
    a("--progress", action=argparse.BooleanOptionalAction, default=None,
      help="progress bar (default: when stdout is a terminal)")


def _run_train(args: argparse.Namespace) -> None:
    with signals_held():  # torch's start-up: a stop during its C++ initialisers would abort, not stop
        from vmbrl3_sb3.app.envs import parse_env_kwargs
        from vmbrl3_sb3.app.hyperparams import parse_hyperparams
        from vmbrl3_sb3.app.train_config import TrainConfig
        from vmbrl3_sb3.app.training import train

    options = {key: value for key, value in vars(args).items() if key in TrainConfig.keys()}
    if "env_kwargs" in options:
        options["env_kwargs"] = parse_env_kwargs(options["env_kwargs"])
    if "hyperparams" in options:
        options["hyperparams"] = parse_hyperparams(options["hyperparams"])
    train(options, resume=args.resume, progress=args.progress, command=args.command_line)


# ------------------------------------------------------------------------------------------ eval, plot, imagine


def _add_eval(p: argparse.ArgumentParser) -> None:
    from vmbrl3_sb3.app.train_config import TrainConfig as D  # the default the help names

    p.add_argument("--model", required=True, help="a model .zip, or a run folder (its final or newest model)")
    p.add_argument("--env", default=None, help=f"{ENV_HELP} (default: the run's, from config.yml)")
    p.add_argument("--env-kwargs", nargs="+", default=None, metavar="KEY:VALUE",
                   help="arguments of the env (YAML values; default: the run's --env-kwargs)")
    p.add_argument("--episodes", type=int, default=10)
    how = p.add_mutually_exclusive_group()
    how.add_argument("--deterministic", dest="deterministic", action="store_true", default=True,
                     help="act with the mode of the policy (the default, as SB3's evaluate_policy)")
    how.add_argument("--stochastic", dest="deterministic", action="store_false",
                     help="sample the actions from the policy instead")
    p.add_argument("--video", default=None, metavar="OUT.mp4", help="write the episodes as an H.264 mp4 video")
    p.add_argument("--json", default=None, metavar="OUT.json", help="write the results as JSON")
    p.add_argument("--seed", type=int, default=0, help="episode k is reset with seed + k")
    p.add_argument("--n-envs", type=int, default=None, metavar="N",
                   help="envs stepped together, the policy acting for all in one batch; episode k is the same with "
                   f"any N (default {D.n_eval_envs}; 1 with --video)")
    p.add_argument("--device", default="auto")


def _run_eval(args: argparse.Namespace) -> None:
    with signals_held():  # torch's start-up (see _run_train)
        from vmbrl3_sb3.app.envs import parse_env_kwargs
        from vmbrl3_sb3.app.evaluation import run_eval

    env_kwargs = None if args.env_kwargs is None else parse_env_kwargs(args.env_kwargs)
    run_eval(args.model, args.env, args.episodes, args.deterministic, args.video, args.json, args.seed, args.device,
             env_kwargs, args.n_envs)


def _add_plot(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", metavar="RUN_DIR|LOG_DIR",
                   help="run folders of vmbrl3 train, or folders holding them (the --log-dir of vmbrl3 train)")
    p.add_argument("--out", required=True, metavar="OUT.png|OUT.pdf|OUT.svg",
                   help="the figure; its suffix sets the format")
    p.add_argument("--table", action="store_true",
                   help="also a markdown table of final scores, and their IQM with its 95%% stratified bootstrap CI "
                   "(OUT.md)")
    p.add_argument("--profile", action="store_true",
                   help="also the performance profile of the final scores (OUT_profile.SUFFIX, rliable)")


def _run_plot(args: argparse.Namespace) -> None:
    from vmbrl3_sb3.app.plotting import plot_runs
    from vmbrl3_sb3.common.io import check_writable

    check_writable(args.out, "--out")
    plot_runs(args.runs, args.out, table=args.table, profile=args.profile)


def _add_imagine(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="a model .zip, or a run folder")
    p.add_argument("--env", default=None, help=f"{ENV_HELP} (default: the run's, from config.yml)")
    p.add_argument("--out", required=True, metavar="OUT.png")
    p.add_argument("--context", type=int, default=5, help="observed frames the model filters")
    p.add_argument("--horizon", type=int, default=15, help="frames it then imagines from the actions alone")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto")


def _run_imagine(args: argparse.Namespace) -> None:
    with signals_held():  # torch's start-up (see _run_train)
        from vmbrl3_sb3.app.imagine import run_imagine

    run_imagine(args.model, args.env, args.out, args.context, args.horizon, args.seed, args.device)


# ------------------------------------------------------------------------------------------ pack, unpack


def _add_pack(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", metavar="RUN_DIR", help="a vmbrl3 train run folder (not while it trains)")
    p.add_argument("--out", required=True, metavar="BUNDLE", help="the bundle folder to make (new or empty)")
    p.add_argument("--without", nargs="+", default=[], metavar="PATTERN",
                   help="glob patterns of the run folder's files to leave out, e.g. best_model.zip 'events.out.*'")


def _run_pack(args: argparse.Namespace) -> None:
    with signals_held():  # torch's start-up (see _run_train)
        from vmbrl3_sb3.app.portable import pack

    manifest = pack(args.run, args.out, tuple(args.without))
    frames = manifest["frames"]
    print(f"packed {manifest['run']} at step {manifest['num_timesteps']} into {args.out}: {frames['blanked']} of "
          f"{frames['stored']} replay frames left to render again ({frames['kept']} kept); "
          f"`vmbrl3 unpack {args.out} --run RUN_DIR` makes the run again")


def _add_unpack(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", metavar="BUNDLE", help="a folder made by vmbrl3 pack")
    p.add_argument("--run", required=True, metavar="RUN_DIR", help="the run folder to make (new or empty)")
    p.add_argument("--env", default=None, help=f"{ENV_HELP} (default: the run's; needed when that is an import path)")
    p.add_argument("--allow-divergence", action="store_true",
                   help="keep episodes whose rewards do not repeat here (another CPU or simulator version) as "
                   "re-simulated, instead of stopping")


def _run_unpack(args: argparse.Namespace) -> None:
    with signals_held():  # torch's start-up (see _run_train)
        from vmbrl3_sb3.app.portable import unpack
        from vmbrl3_sb3.app.run_folder import resume_command

    record = unpack(args.bundle, args.run, args.env, args.allow_divergence)
    differ = record["versions_differ"]
    print(f"unpacked step {record['num_timesteps']} into {args.run}: {record['frames_rendered']} frames rendered "
          f"again in {record['seconds']} s, {record['frames_identical_fraction']:.2%} identical to the packed ones, "
          f"rewards within {record['reward_max_abs_diff']:.3g}"
          + (f" ({record['episodes_diverged']} episodes re-simulated as they came out here)"
             if record["episodes_diverged"] else "")
          + (f"; versions differ from the pack's: {differ}" if differ else "")
          + f"; `{resume_command(args.run)}` continues it")


# ------------------------------------------------------------------------------------------ zoo


def _add_zoo(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="zoo_command", required=True, metavar="{list,show,hyperparams,rl-zoo,push,pull}")
    sub.add_parser("list", help="the pre-trained checkpoints of zoo_configs/pretrained.yml, present or not")
    show = sub.add_parser("show", help="one checkpoint's entry, where it is, or how to build it")
    show.add_argument("name")
    hyper = sub.add_parser("hyperparams", help="the merged hyperparameters of an env id (zoo_configs/vmbrl3.yml)")
    hyper.add_argument("env_id")
    hyper.add_argument("--size", choices=("tiny", "small", "paper"), default=None, help="for this size preset")
    from vmbrl3_sb3.app.zoo_commands import add_zoo_commands

    add_zoo_commands(sub)


def _entry(name: str) -> dict[str, Any]:
    from vmbrl3_sb3.common.zoo import registry

    entries = registry()
    if name not in entries:
        nearest = difflib.get_close_matches(name, list(entries), n=3, cutoff=0.0)
        hint = f"; nearest: {', '.join(nearest)}" if nearest else "; the zoo holds none (vmbrl3 zoo list)"
        raise UnknownName(f"no pre-trained checkpoint {name!r} in the zoo{hint}")
    return entries[name]


def _run_zoo(args: argparse.Namespace) -> None:
    import yaml

    from vmbrl3_sb3.app.zoo_commands import ZOO_COMMANDS
    from vmbrl3_sb3.common import zoo

    if args.zoo_command in ZOO_COMMANDS:
        ZOO_COMMANDS[args.zoo_command](args)
        return
    if args.zoo_command == "hyperparams":
        if ":" not in args.env_id:
            import gymnasium as gym

            import wrappers

            if args.env_id not in gym.registry:
                wrappers.make(args.env_id)  # the error names the nearest ids
        explicit = {"size": args.size} if args.size else {}
        from vmbrl3_sb3.app.hyperparams import NOT_HYPERPARAMS, agent_defaults

        print(f"# {args.env_id}: VMBRL3's defaults, then zoo_configs/vmbrl3.yml's group and own entry"
              + (f", size {args.size}" if args.size else ""))
        defaults = agent_defaults()
        merged = {k: v for k, v in defaults.items() if k not in NOT_HYPERPARAMS and k != "policy_kwargs"}
        merged.update(zoo.zoo_arguments(args.env_id, explicit, defaults))
        print(yaml.safe_dump(merged, sort_keys=False), end="")
        return
    if args.zoo_command == "show":
        entry = _entry(args.name)
        print(yaml.safe_dump({args.name: entry}, sort_keys=False), end="")
        found = zoo.locate(args.name)
        if found is not None:
            print(f"present: {found}")
        else:
            print(f"missing; build it with:\n{zoo.build_hint(entry)}")
        return
    entries = zoo.registry()
    if not entries:
        print(f"the zoo holds no pre-trained checkpoints ({zoo.zoo_dir() / 'pretrained.yml'} lists none)")
        return
    rows = [("NAME", "SIZE", "PRESENT", "FILE", "DESCRIPTION")]
    for name, entry in entries.items():
        present = "yes" if zoo.locate(name) is not None else "no"
        rows.append((name, str(entry.get("size", "")), present, str(entry.get("file", "")),
                     str(entry.get("description", "")).strip().replace("\n", " ")))
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    for row in rows:
        print("  ".join(cell.ljust(width) for cell, width in zip(row[:4], widths, strict=True)) + "  " + row[4])
    for name, entry in entries.items():
        if zoo.locate(name) is None:
            print(f"\n{name} is missing; build it with:\n{zoo.build_hint(entry)}")


# ------------------------------------------------------------------------------------------ collect, pretrain


def _add_collect(p: argparse.ArgumentParser) -> None:
    from vmbrl3_sb3.pretraining.collect import add_collect_arguments

    add_collect_arguments(p)


def _run_collect(args: argparse.Namespace) -> None:
    with signals_held():  # torch's start-up (see _run_train)
        from vmbrl3_sb3.common.io import check_writable
        from vmbrl3_sb3.pretraining.collect import run_collect

    check_writable(args.out, "--out", folder=True)
    run_collect(args)


def _add_pretrain(p: argparse.ArgumentParser) -> None:
    from vmbrl3_sb3.pretraining.pretrain_config import add_pretrain_arguments

    add_pretrain_arguments(p)


def _run_pretrain(args: argparse.Namespace) -> None:
    with signals_held():  # torch's start-up (see _run_train)
        from vmbrl3_sb3.pretraining.pretrain import run_pretrain

    run_pretrain(args)


# ------------------------------------------------------------------------------------------ the parser

Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], None], tuple[str, ...]]
COMMANDS: tuple[Command, ...] = (
    ("collect", _add_collect, _run_collect, (
        "render task-agnostic videos for pre-training",
        "vmbrl3 collect metaworld --out data/mw --episodes-per-task 2",
        "vmbrl3 collect dmc --out data/dmc --tasks cheetah-run,walker-walk --episodes-per-task 10",
        "vmbrl3 collect dmc --help")),
    ("pretrain", _add_pretrain, _run_pretrain, (
        "pre-train the encoder (stage 1) and the action-free world model (stage 2) on videos",
        "vmbrl3 pretrain --data data/mw --out metaworld-small.safetensors --size small --steps 20000",
        "torchrun --nproc_per_node 2 -m vmbrl3_sb3.pretraining.pretrain --data data/mw --out ckpt.safetensors")),
    ("train", _add_train, _run_train, (
        "train an agent on a task, with evaluations and resumable checkpoints",
        "vmbrl3 train --env DMC-cheetah-run --steps 250000 --seed 0",
        "vmbrl3 train --env MW-drawer-open --pretrained none --variant scratch --n-envs 4",
        "vmbrl3 train --env DMC-walker-walk -p batch_size=32 -p learning_rate=1e-4 --size tiny",
        "vmbrl3 train --env MW-drawer-open --env-kwargs camera:corner3 --tensorboard-log tb",
        "vmbrl3 train --env my_pkg.envs:MyPixelEnv --pretrained path/to/ckpt.safetensors",
        "vmbrl3 train --resume runs/DMC-cheetah-run_vmbrl3_s0 --steps 500000")),
    ("eval", _add_eval, _run_eval, (
        "evaluate a trained agent: returns, success rate, lengths, and a video",
        "vmbrl3 eval --model runs/DMC-cheetah-run_vmbrl3_s0 --episodes 10",
        "vmbrl3 eval --model runs/DMC-cheetah-run_vmbrl3_s0 --episodes 10 --stochastic",
        "vmbrl3 eval --model agent.zip --env MW-drawer-open --video drawer.mp4 --json drawer.json")),
    ("plot", _add_plot, _run_plot, (
        "learning curves over seeds (mean, 95% bootstrap CI of the mean over seeds), final scores and their IQM",
        "vmbrl3 plot runs/DMC-cheetah-run_* --out cheetah.png",
        "vmbrl3 plot runs --out curves.pdf --table --profile")),
    ("imagine", _add_imagine, _run_imagine, (
        "observed frames beside what the world model imagines from the same actions",
        "vmbrl3 imagine --model runs/DMC-cheetah-run_vmbrl3_s0 --out strip.png",
        "vmbrl3 imagine --model agent.zip --env DMC-cheetah-run --out strip.png --context 5 --horizon 30")),
    ("pack", _add_pack, _run_pack, (
        "carry a run to another machine: its newest checkpoint without the replay's frames, which unpack renders again",
        "vmbrl3 pack runs/DMC-cheetah-run_vmbrl3_s0 --out cheetah.pack",
        "vmbrl3 pack runs/DMC-cheetah-run_vmbrl3_s0 --out cheetah.pack --without best_model.zip 'events.out.*'")),
    ("unpack", _add_unpack, _run_unpack, (
        "make a run folder from a vmbrl3 pack bundle, the replay's frames rendered again from its seeds and actions",
        "vmbrl3 unpack cheetah.pack --run runs/DMC-cheetah-run_vmbrl3_s0",
        "vmbrl3 unpack dot.pack --run runs/dot --env my_pkg.envs:MyPixelEnv")),
    ("zoo", _add_zoo, _run_zoo, (
        "what the zoo holds: pre-trained checkpoints and hyperparameters",
        "vmbrl3 zoo list",
        "vmbrl3 zoo show metaworld-small",
        "vmbrl3 zoo hyperparams DMC-cheetah-run",
        "vmbrl3 zoo rl-zoo --out hyperparams/vmbrl3.yml",
        "vmbrl3 zoo push runs/DMC-cheetah-run_vmbrl3_s0/final_model.zip --repo-id me/vmbrl3-cheetah",
        "vmbrl3 zoo pull me/vmbrl3-cheetah final_model.zip --out cheetah.zip",
        "vmbrl3 zoo pull metaworld-small")),
)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``vmbrl3`` parser; only ``command``'s arguments are added (the others' modules stay unimported)."""
    parser = argparse.ArgumentParser(
        prog="vmbrl3", formatter_class=_Formatter,
        description="VMBRL3: visual model-based RL with a pre-trained world model (Stable-Baselines3 style).",
        epilog=_examples("vmbrl3 collect metaworld --out data/mw",
                         "vmbrl3 pretrain --data data/mw --out mw.safetensors",
                         "vmbrl3 train --env DMC-cheetah-run --pretrained mw.safetensors",
                         "vmbrl3 eval --model runs/DMC-cheetah-run_vmbrl3_s0 --video cheetah.mp4",
                         "vmbrl3 plot runs/* --out curves.png --table", "vmbrl3 <command> --help"),
    )
    parser.add_argument("--debug", action="store_true", default=False, help="show tracebacks of errors")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="<command>")
    for name, add, run, (help_, *examples) in COMMANDS:
        sub = _parser(name, subparsers, help_, *examples)
        sub.set_defaults(func=run)
        if name == command:
            add(sub)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def _message(err: BaseException) -> str:
    if isinstance(err, UnknownName) and len(err.args) == 1 and isinstance(err.args[0], str):
        return err.args[0]
    return str(err) or type(err).__name__


def _os_message(err: OSError) -> str:
    """A disk-full or not-writable error as one line: what, which file, what to do."""
    if err.strerror != os.strerror(err.errno or 0):
        return str(err.strerror)  # a message of its own, naming the file (e.g. a checkpoint's: what is intact)
    where = f" ({err.filename})" if err.filename else ""
    if err.errno == errno.ENOSPC:
        return f"{err.strerror}{where}; free space on that disk and run again"
    return (f"{err.strerror}{where}: cannot write there; pass a writable place (--out, --json, --video, --log-dir) "
            "or fix its permissions")


_on_sigterm = stop_now  # raises Terminated; a StopRequest entered later still sees a stop that was swallowed


def _format_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                    line: str | None = None) -> str:
    """The package's own user warnings as one line ``vmbrl3: warning: ...``; any other warning as Python shows it."""
    if issubclass(category, UserWarning) and f"{os.sep}vmbrl3_sb3{os.sep}" in filename:
        return f"vmbrl3: warning: {message}\n"
    return _PYTHON_FORMAT(message, category, filename, lineno, line)


_PYTHON_FORMAT = warnings.formatwarning


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``vmbrl3 ARGS``; returns the exit code (0, 2 for a user error, 130 on Ctrl-C, 143 on SIGTERM)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(_command_of(argv)).parse_args(argv)
    args.command_line = shlex.join(["vmbrl3", *argv])
    previous = signal.getsignal(signal.SIGTERM)
    if previous == signal.SIG_DFL and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)  # e.g. a job scheduler's stop: say where to resume
    warnings.formatwarning = _format_warning
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("once", UserWarning)  # e.g. the settings are merged both to name and to run
            return _run(args)
    finally:
        warnings.formatwarning = _PYTHON_FORMAT
        if signal.getsignal(signal.SIGTERM) is _on_sigterm:
            signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    try:
        args.func(args)
    except USER_ERRORS as err:
        if args.debug:
            raise
        print(f"vmbrl3: error: {_message(err)}", file=sys.stderr)
        return 2
    except OSError as err:
        if args.debug or err.errno not in (errno.ENOSPC, *NOT_WRITABLE):
            raise
        print(f"vmbrl3: error: {_os_message(err)}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, RuntimeError) as err:
        interrupt = _interrupt_of(err)
        if args.debug or interrupt is None:
            raise
        terminated = isinstance(interrupt, Terminated)
        print(f"vmbrl3: {'terminated (SIGTERM)' if terminated else 'interrupted'}", file=sys.stderr)
        return 143 if terminated else 130
    return 0


def _interrupt_of(err: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM (:class:`Terminated`) behind ``err``: itself, or the cause of an error that wraps it
    (Python wraps what a signal handler raises inside a class body's ``__set_name__`` in a RuntimeError, e.g. while
    torch imports its compiler at start-up)."""
    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, KeyboardInterrupt):
            return err
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return None


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["Terminated", "UnknownName", "build_parser", "main"]
