"""``vmbrl3 pretrain``'s settings as one dataclass, its flags (their defaults read from it), the checks that fill
the per-stage settings from the shared ones, and the command line a checkpoint records.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from vmbrl3_sb3.common.checkpoint import load_pretrained
from vmbrl3_sb3.common.presets import PRESETS
from vmbrl3_sb3.common.validation import resolve_device
from vmbrl3_sb3.nets.encoders import ENCODER_KINDS

#: Settings a resumed run must share with the run that wrote the training state.
RESUME_KEYS = ("data", "size", "encoder", "stage", "interleave", "init", "seed", "batch_size1", "batch_size2",
               "seq_len", "mask_ratio", "val_fraction")


@dataclass
class PretrainConfig:
    """Everything ``vmbrl3 pretrain`` takes (see ``--help`` for each flag).

    ``steps`` sets both stages' steps unless ``steps1``/``steps2`` do; ``batch_size`` and ``lr`` fill
    whichever of ``batch_size1``/``batch_size2`` and ``lr1``/``lr2`` belong to the one stage being run.
    Stage 1's batch is in frames, stage 2's in sequences of ``seq_len`` frames.
    """

    data: str
    out: str
    size: str | None = None
    stage: str = "all"
    steps: int | None = None
    steps1: int | None = None
    steps2: int | None = None
    encoder: str | None = None
    init: str | None = None
    batch_size: int | None = None
    batch_size1: int = 64
    batch_size2: int = 16
    seq_len: int = 50
    lr: float | None = None
    lr1: float = 3e-4
    lr2: float = 3e-4
    warmup: int = 500
    mask_ratio: float | None = None
    interleave: bool = False
    kl_balance: float = 0.8
    free_nats: float = 1.0
    kl_scale: float = 1.0
    log_dir: str | None = None
    log_every: int = 50
    eval_every: int = 1000
    eval_batches: int = 4
    checkpoint_every: int = 500
    seed: int = 0
    workers: int = 0
    val_fraction: float = 0.05
    device: str = "auto"
    feature_cache: str = "auto"
    resume: bool = True
    stop_after: int | None = None
    time_limit: float | None = None
    debug_dump: str | None = None
    command: str | None = None


def resolve_config(cfg: PretrainConfig) -> PretrainConfig:
    """Fill the per-stage settings from the shared ones and check them; a ValueError says what is wrong."""
    cfg = dataclasses.replace(cfg)
    resolve_device(cfg.device, "--device")
    if cfg.stage not in ("1", "2", "all"):
        raise ValueError(f"--stage must be 1, 2 or all, got {cfg.stage!r}")
    if cfg.interleave and cfg.stage != "all":
        raise ValueError("--interleave trains both stages together: use it with --stage all")
    init_config = load_pretrained(cfg.init).config if cfg.init else {}
    for key, default in (("size", "small"), ("encoder", "conv_mae")):
        given, there = getattr(cfg, key), init_config.get(key)
        if given is not None and there is not None and given != there:
            raise ValueError(f"--{key} {given} does not match the --init checkpoint's {key} {there}")
        setattr(cfg, key, given or there or default)
    if cfg.size not in PRESETS:
        raise ValueError(f"unknown --size {cfg.size!r}; choose one of {sorted(PRESETS)}")
    if cfg.encoder not in ENCODER_KINDS:
        raise ValueError(f"unknown --encoder {cfg.encoder!r}; choose one of {list(ENCODER_KINDS)}")
    if cfg.stage == "2" and not cfg.init:
        raise ValueError("--stage 2 trains on a frozen stage-1 encoder: give it with --init CKPT (or use --stage all)")
    single = {"1": "1", "2": "2"}.get(cfg.stage) or ("2" if cfg.interleave else None)
    for name in ("batch_size", "lr"):
        value = getattr(cfg, name)
        if value is None:
            continue
        if single is None:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} is ambiguous with --stage all: use {flag}1 (stage 1, frames) and "
                             f"{flag}2 (stage 2, sequences)")
        setattr(cfg, f"{name}{single}", value)
    cfg.steps1 = cfg.steps1 if cfg.steps1 is not None else cfg.steps
    cfg.steps2 = cfg.steps2 if cfg.steps2 is not None else cfg.steps
    need = {"1": ["steps1"], "2": ["steps2"], "all": ["steps2"] if cfg.interleave else ["steps1", "steps2"]}
    for name in need[cfg.stage]:
        if getattr(cfg, name) is None or getattr(cfg, name) < 1:
            raise ValueError(f"give the number of training steps with --steps N (or --{name} N)")
    if cfg.mask_ratio is None:
        cfg.mask_ratio = 0.0 if cfg.encoder == "cnn" else 0.75
    if cfg.seq_len < 2:
        raise ValueError("--seq-len must be at least 2")
    if cfg.eval_batches < 1 or cfg.log_every < 1:
        raise ValueError("--eval-batches and --log-every must be at least 1")
    return cfg


def add_pretrain_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``vmbrl3 pretrain``'s flags to ``parser``."""
    d = PretrainConfig(data="", out="")
    a = parser.add_argument
    a("--data", required=True, help="folder of .npz episodes / .mp4 .avi .webm videos (vmbrl3 collect)")
    a("--out", required=True, help="checkpoint to write (.safetensors); its training state goes to OUT.state.pt")
    a("--size", choices=sorted(PRESETS), default=None, help="size preset (default small, or the --init one's)")
    a("--stage", choices=("1", "2", "all"), default=d.stage, help="1: encoder, 2: world model, all: 1 then 2")
    a("--steps", type=int, default=None, help="training steps of each stage")
    a("--steps1", type=int, default=None, help="stage-1 steps (overrides --steps)")
    a("--steps2", type=int, default=None, help="stage-2 (or interleaved) steps (overrides --steps)")
    a("--encoder", choices=ENCODER_KINDS, default=None, help="encoder kind (default conv_mae)")
    a("--init", default=None, help="start from this pre-trained checkpoint (a stage-1 one for --stage 2)")
    a("--batch-size", type=int, default=None, help="batch of the one stage run (frames for 1, sequences for 2)")
    a("--batch-size1", type=int, default=d.batch_size1, help="stage-1 batch in frames")
    a("--batch-size2", type=int, default=d.batch_size2, help="stage-2 batch in sequences")
    a("--seq-len", type=int, default=d.seq_len, help="stage-2 sequence length")
    a("--lr", type=float, default=None, help="learning rate of the one stage run")
    a("--lr1", type=float, default=d.lr1, help="stage-1 learning rate (AdamW)")
    a("--lr2", type=float, default=d.lr2, help="stage-2 learning rate (Adam, eps 1e-5)")
    a("--warmup", type=int, default=d.warmup, help="stage-1 linear warmup steps")
    a("--mask-ratio", type=float, default=None, help="stage-1 mask ratio (default 0.75; 0 for cnn)")
    a("--interleave", action="store_true", help="train both stages together, one step of each per iteration")
    a("--kl-balance", type=float, default=d.kl_balance)
    a("--free-nats", type=float, default=d.free_nats)
    a("--kl-scale", type=float, default=d.kl_scale, help="beta_tf of eq. 4: the weight of the task-agnostic KL")
    a("--log-dir", default=None, help="tensorboard logs and PNGs (default runs/pretrain/<out stem>)")
    a("--log-every", type=int, default=d.log_every, help="log training losses every K steps")
    a("--eval-every", type=int, default=d.eval_every, help="validate every K steps (0: only at the end)")
    a("--eval-batches", type=int, default=d.eval_batches, help="validation batches per evaluation")
    a("--checkpoint-every", type=int, default=d.checkpoint_every, help="write the training state every K steps")
    a("--seed", type=int, default=d.seed)
    a("--workers", type=int, default=d.workers, help="DataLoader worker processes")
    a("--val-fraction", type=float, default=d.val_fraction, help="share of rollouts held out for validation")
    a("--device", default=d.device, help="auto (CUDA when present), cpu, cuda, cuda:1, ...")
    a("--feature-cache", choices=("auto", "on", "off"), default=d.feature_cache,
      help="stage 2: keep the frozen encoder's tokens of every frame in RAM (float16)")
    a("--no-resume", dest="resume", action="store_false", help="ignore an existing training state")
    a("--stop-after", type=int, default=None, help="stop (state saved) after this many steps of this invocation")
    a("--time-limit", type=float, default=None, help="stop (state saved) after this many minutes")
    a("--debug-dump", default=None, help="each rank writes a hash of its parameters here at the end")


def config_from_args(args: argparse.Namespace, argv: Sequence[str] | None = None) -> PretrainConfig:
    """The config of parsed ``vmbrl3 pretrain`` arguments, with the command line to record (:func:`command_line`)."""
    fields = {f.name for f in dataclasses.fields(PretrainConfig)}
    config = PretrainConfig(**{k: v for k, v in vars(args).items() if k in fields})
    config.command = command_line(argv, getattr(args, "command_line", None))
    return config


def command_line(argv: Sequence[str] | None = None, given: str | None = None) -> str:
    """The command line to type again: ``given`` (the ``vmbrl3`` CLI's),
    ``python -m vmbrl3_sb3.pretraining.pretrain ARGV`` or this process's, behind ``torchrun --nproc_per_node N``
    when run under torchrun."""
    if given:
        base = shlex.split(given)
    elif argv is not None or Path(sys.argv[0]).name in ("pretrain.py", "__main__.py"):
        base = ["python", "-m", "vmbrl3_sb3.pretraining.pretrain", *(sys.argv[1:] if argv is None else argv)]
    else:
        base = [Path(sys.argv[0]).name, *sys.argv[1:]]
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        torchrun = ["torchrun", "--nproc_per_node", os.environ.get("LOCAL_WORLD_SIZE", str(world))]
        base = [*torchrun, *base[1:]] if base[:2] == ["python", "-m"] else [*torchrun, "--no-python", *base]
    return shlex.join(base)
