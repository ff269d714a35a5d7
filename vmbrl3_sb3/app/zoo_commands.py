"""``vmbrl3 zoo rl-zoo | push | pull``: the rl-zoo hyperparameter file, and sharing files on the Hugging Face Hub.

Each command imports its module only when it runs, so ``vmbrl3 zoo --help`` stays fast.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import yaml

__all__ = ["ZOO_COMMANDS", "add_zoo_commands"]


def add_zoo_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``rl-zoo``, ``push`` and ``pull`` to ``vmbrl3 zoo``'s subparsers."""
    rl_zoo = sub.add_parser("rl-zoo", help="write an rl-baselines3-zoo hyperparameter file from zoo_configs/vmbrl3.yml")
    rl_zoo.add_argument("--out", required=True, metavar="OUT.yml", help="e.g. hyperparams/vmbrl3.yml")
    rl_zoo.add_argument("--n-timesteps", type=int, default=None, help="n_timesteps of every entry (default 250000)")
    rl_zoo.add_argument("--size", choices=("tiny", "small", "paper"), default=None,
                        help="size preset of every entry, with its checkpoints (default: the zoo's)")
    rl_zoo.add_argument("--env", action="append", default=None, metavar="ID",
                        help="only these env ids (repeat it; default: every DMC-* and MW-* id and the zoo's own)")
    push = sub.add_parser("push", help="upload an agent .zip or a pre-trained .safetensors to the Hugging Face Hub")
    push.add_argument("file", help="an agent zip (model.save) or a checkpoint (vmbrl3 pretrain)")
    push.add_argument("--repo-id", required=True, metavar="USER/NAME", help="the model repository (created if new)")
    push.add_argument("--path-in-repo", default=None, help="the file's name there (default: its own)")
    push.add_argument("--revision", default=None, help="branch to commit to (default main)")
    push.add_argument("--private", action="store_true", help="create the repository private")
    push.add_argument("--message", default=None, help="commit message")
    pull = sub.add_parser("pull", help="download a zoo checkpoint by name, or a file of a Hub repository, verified")
    pull.add_argument("source", metavar="NAME|USER/NAME", help="a pretrained.yml name, or a Hub repository")
    pull.add_argument("filename", nargs="?", default=None, help="the file in the repository (with USER/NAME)")
    pull.add_argument("--out", default=None, help="where to put it (default: checkpoints in the zoo cache, "
                                                  "agents in the current folder)")
    pull.add_argument("--revision", default=None, help="branch, tag or commit (default main)")
    pull.add_argument("--sha256", default=None, metavar="HEX", help="expected digest (default: the repo's .sha256)")


def _run_rl_zoo(args: argparse.Namespace) -> None:
    from vmbrl3_sb3.app.rl_zoo import DEFAULT_N_TIMESTEPS, write_rl_zoo_hyperparams

    steps = DEFAULT_N_TIMESTEPS if args.n_timesteps is None else args.n_timesteps
    path = write_rl_zoo_hyperparams(args.out, env_ids=args.env, n_timesteps=steps, size=args.size)
    print(f"rl-zoo hyperparameters for VMBRL3: {path}\n"
          "train with: python -c 'from rl_zoo3.utils import ALGOS; from vmbrl3_sb3 import VMBRL3; "
          "ALGOS[\"vmbrl3\"] = VMBRL3; from rl_zoo3.train import train; train()' --algo vmbrl3 "
          f"--env DMC-cheetah-run --gym-packages wrappers --conf-file {path}")


def _run_push(args: argparse.Namespace) -> None:
    from vmbrl3_sb3.app.hub import push

    pushed = push(args.file, args.repo_id, path_in_repo=args.path_in_repo, revision=args.revision,
                  private=args.private, commit_message=args.message)
    print(f"pushed {args.file} ({pushed.bytes} bytes, sha256 {pushed.sha256}) and {pushed.path_in_repo}.sha256: "
          f"{pushed.url}\ncommit: {pushed.commit_url}")
    if pushed.entry:
        name = pushed.path_in_repo.rsplit("/", 1)[-1].removesuffix(".safetensors")
        print("add this entry to zoo_configs/pretrained.yml (with description, data and commands) to use it by name:")
        print(yaml.safe_dump({name: pushed.entry}, sort_keys=False), end="")
    else:
        print(f"others get it with: vmbrl3 zoo pull {args.repo_id} {pushed.path_in_repo}")


def _run_pull(args: argparse.Namespace) -> None:
    if args.filename is None:
        from vmbrl3_sb3.common.zoo import resolve_pretrained

        if args.sha256 or args.revision or args.out:
            raise ValueError("--sha256, --revision and --out go with a Hub repository and file "
                             "(vmbrl3 zoo pull USER/NAME FILE); a zoo name has its own")
        print(f"{args.source}: {resolve_pretrained(args.source)} (sha256 verified)")
        return
    from vmbrl3_sb3.app.hub import pull

    path = pull(args.source, args.filename, out=args.out, revision=args.revision, sha256=args.sha256)
    use = "--pretrained" if path.suffix == ".safetensors" else "vmbrl3 eval --model"
    print(f"pulled {args.source}/{args.filename} (sha256 verified): {path}\nuse it with: {use} {path}")


ZOO_COMMANDS: dict[str, Callable[[argparse.Namespace], None]] = {
    "rl-zoo": _run_rl_zoo, "push": _run_push, "pull": _run_pull,
}
