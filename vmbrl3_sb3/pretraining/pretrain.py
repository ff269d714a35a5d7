"""Pre-training on videos: stage 1 (masked autoencoder) and stage 2 (action-free world model).

``python -m vmbrl3_sb3.pretraining.pretrain --data DIR --out CKPT --steps N`` (or ``vmbrl3 pretrain``; under
``torchrun --nproc_per_node N -m vmbrl3_sb3.pretraining.pretrain ...`` it trains with DDP) writes a ``save_pretrained``
checkpoint whose ``info`` records validation losses, steps, the data and the command line.

- Stage 1 trains the encoder to reconstruct masked frames (mask 0.75; 0 for ``cnn``): AdamW (betas 0.9/0.95,
  eps 1e-8, weight decay 0.05 on matrices, as MAE), lr 3e-4 after a linear warmup (``--warmup`` steps), then
  constant.
- Stage 2 trains :class:`~vmbrl3_sb3.agent.world_model.TaskAgnosticModel` (eq. 4) on the frozen encoder's mask-0
  tokens of ``seq_len``-frame windows: Adam (lr 3e-4, eps 1e-5, DreamerV2), KL balance 0.8, free nats 1.
  With a frozen encoder the tokens of every frame are computed once and kept in RAM as float16
  (``--feature-cache``), which removes the encoder's forward pass from every step.
- ``--interleave`` trains both at once, one encoder step then one world-model step per iteration (the public
  code's schedule; the world model sees the current encoder's tokens, detached).

Both stages clip gradients at norm 100. Constant learning rates (after warmup) keep a longer ``--steps`` on
rerun a plain continuation. A training state (weights, optimizers, step, RNG states of every rank) is written
atomically to ``<out>.state.pt`` every ``--checkpoint-every`` steps, when a stage ends, at ``--stop-after`` /
``--time-limit``, and on the first Ctrl-C or SIGTERM (single process; the command then exits with 130 / 143, not
0); rerunning the same command resumes from it (``--no-resume`` starts over) and continues exactly as if never
stopped. A stop also writes the weights so far to ``<out stem>.partial.safetensors``, a checkpoint that loads
like ``out`` (its ``info["partial"]`` says how far it got), removed once ``out`` is written.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset

from vmbrl3_sb3.agent.allocator import keep_freed_memory
from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
from vmbrl3_sb3.common.checkpoint import load_pretrained, model_config, save_pretrained
from vmbrl3_sb3.common.images import grid as image_grid
from vmbrl3_sb3.common.images import to_uint8, write_png
from vmbrl3_sb3.common.io import atomic_write, atomic_write_bytes, check_writable
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.common.stopping import StopRequest, Terminated
from vmbrl3_sb3.nets import make_encoder
from vmbrl3_sb3.nets.encoders import Encoder
from vmbrl3_sb3.pretraining.data import FrameDataset, SequenceDataset, VideoFolder
from vmbrl3_sb3.pretraining.open_loop import CONTEXT, open_loop_errors
from vmbrl3_sb3.pretraining.pretrain_config import (
    RESUME_KEYS,
    PretrainConfig,
    add_pretrain_arguments,
    config_from_args,
    resolve_config,
)
from vmbrl3_sb3.pretraining.pretrain_data import LossOf, StreamSampler, TokenWindows, setup_distributed

STATE_FORMAT = "vmbrl3-pretrain-state-1"
IMAGE_SIZE = 64
GRAD_CLIP = 100.0
# ------------------------------------------------------------------------------------------------ helpers


def _mae_optimizer(encoder: nn.Module, lr: float) -> torch.optim.Optimizer:
    """AdamW as MAE: betas (0.9, 0.95), weight decay 0.05 on matrices only (not on biases and norms)."""
    decay = [p for p in encoder.parameters() if p.ndim >= 2]
    rest = [p for p in encoder.parameters() if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": 0.05}, {"params": rest, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=lr, betas=(0.9, 0.95))


def _param_hash(*modules: nn.Module | None) -> str:
    digest = hashlib.sha256()
    for module in modules:
        if module is not None:
            for name, tensor in sorted(module.state_dict().items()):
                digest.update(name.encode())
                digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------------ trainer


class Pretrainer:
    """Runs the phases of a pre-training run (``mae``, ``wm`` or ``joint``), resuming from a training state.

    :param config: the run's settings, already resolved by :func:`resolve_config`.
    """

    def __init__(self, config: PretrainConfig) -> None:
        self.cfg = cfg = config
        self.dist = setup_distributed(cfg.device)
        if self.dist.device.type == "cpu":
            keep_freed_memory()
        self.out = Path(cfg.out)
        self.state_path = self.out.with_name(self.out.name + ".state.pt")
        self.partial_path = self.out.with_name(f"{self.out.stem}.partial{self.out.suffix}")
        self.log_dir = Path(cfg.log_dir) if cfg.log_dir else Path("runs") / "pretrain" / self.out.stem
        if self.dist.main:  # before stage 1, not after it
            check_writable(self.out, "--out")
            check_writable(self.log_dir, "--log-dir", folder=True)
        stages = (("mae", cfg.steps1, "1"), ("wm", cfg.steps2, "2"))
        self.phases: list[tuple[str, int]] = (
            [("joint", cfg.steps2)] if cfg.interleave else [(n, s) for n, s, k in stages if cfg.stage in ("all", k)]
        )
        self.folder = VideoFolder(cfg.data, IMAGE_SIZE, min_length=1)
        self.train_ids, self.val_ids = self.folder.split(cfg.val_fraction, cfg.seed)
        if not self.val_ids:
            self.log(f"warning: {cfg.data} has a single rollout: validation uses the training videos")
        self.eval_ids = self.val_ids or self.train_ids
        torch.manual_seed(cfg.seed)  # the same initial weights on every rank
        preset = get_preset(cfg.size)
        self.encoder: Encoder = make_encoder(cfg.encoder, preset, IMAGE_SIZE).to(self.dist.device)
        needs_wm = any(name != "mae" for name, _ in self.phases)
        self.wm = (
            TaskAgnosticModel(self.encoder.num_tokens, self.encoder.token_dim, preset).to(self.dist.device)
            if needs_wm else None
        )
        self.init_info: dict[str, Any] = {}
        if cfg.init:
            self._load_init(cfg.init)
        self.opt_mae = _mae_optimizer(self.encoder, cfg.lr1)
        self.opt_wm = torch.optim.Adam(self.wm.parameters(), lr=cfg.lr2, eps=1e-5) if self.wm is not None else None
        torch.manual_seed(cfg.seed * 1000 + self.dist.rank + 1)  # masks and latent samples differ between ranks
        self.phase, self.step, self.results, self.done = 0, 0, {}, False
        self._tokens: dict[int, torch.Tensor] | None = None
        self._writer: Any = None
        self._stop = StopRequest(lambda name: f"{name}: stopping after this step with the state saved "
                                              f"({name} again aborts without saving)")
        self.started = time.perf_counter()

    # -------------------------------------------------------------------------------------- bookkeeping

    def log(self, text: str) -> None:
        if self.dist.main:
            print(text, flush=True)

    @property
    def writer(self) -> Any:
        if self._writer is None and self.dist.main:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.log_dir))
        return self._writer

    def _load_init(self, path: str) -> None:
        ckpt = load_pretrained(path)
        self.encoder.load_state_dict(ckpt.encoder)
        if ckpt.task_agnostic and self.wm is not None:
            self.wm.load_state_dict(ckpt.task_agnostic)
        self.init_info = {"path": str(path), "config": ckpt.config, "stages": ckpt.info.get("stages", {}),
                          "data": ckpt.info.get("data")}
        self.log(f"initialised from {path} ({', '.join(k for k in ('encoder', 'task_agnostic') if getattr(ckpt, k))})")

    def _resume_config(self) -> dict[str, Any]:
        cfg = dataclasses.asdict(self.cfg)
        cfg["data"] = str(Path(self.cfg.data).resolve())
        return {k: cfg[k] for k in RESUME_KEYS}

    def save_state(self) -> None:
        """Write the training state atomically (rank 0), with every rank's RNG state."""
        rng = torch.get_rng_state()
        cuda_rng = torch.cuda.get_rng_state(self.dist.device) if self.dist.device.type == "cuda" else None
        rngs = [(rng, cuda_rng)]
        if self.dist.world > 1:
            rngs = [None] * self.dist.world
            dist.all_gather_object(rngs, (rng, cuda_rng))
        if not self.dist.main:
            return
        state = {
            "format": STATE_FORMAT, "phase": self.phase, "step": self.step, "done": self.done,
            "config": json.dumps(self._resume_config()), "results": json.dumps(self.results),
            "encoder": self.encoder.state_dict(), "opt_mae": self.opt_mae.state_dict(),
            "wm": self.wm.state_dict() if self.wm is not None else {},
            "opt_wm": self.opt_wm.state_dict() if self.opt_wm is not None else {},
            "rng": [r for r, _ in rngs], "cuda_rng": [c for _, c in rngs if c is not None],
        }
        atomic_write(self.state_path, lambda f: torch.save(state, f))

    def load_state(self) -> bool:
        """Resume from the training state if there is one; returns whether it did."""
        if not (self.cfg.resume and self.state_path.is_file()):
            return False
        state = torch.load(self.state_path, map_location=self.dist.device, weights_only=True)
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"{self.state_path} is not a vmbrl3 pre-training state; remove it or pass --no-resume")
        old, new = json.loads(state["config"]), self._resume_config()
        wrong = [f"{k}: {old.get(k)!r} then, {new[k]!r} now" for k in RESUME_KEYS if old.get(k) != new[k]]
        if wrong:
            raise ValueError(
                f"the training state {self.state_path} is of a run with other settings ({'; '.join(wrong)}); "
                "rerun with those settings to resume, or pass --no-resume to start over"
            )
        self.encoder.load_state_dict(state["encoder"])
        self.opt_mae.load_state_dict(state["opt_mae"])
        if self.wm is not None:
            self.wm.load_state_dict(state["wm"])
            self.opt_wm.load_state_dict(state["opt_wm"])
        self.phase, self.step, self.done = state["phase"], state["step"], state["done"]
        self.results = json.loads(state["results"])
        last, steps = self.phases[-1]
        if self.phase == len(self.phases) and self.results.get(last, {}).get("steps", steps) < steps:
            self.phase, self.step, self.done = len(self.phases) - 1, self.results[last]["steps"], False
        if len(state["rng"]) == self.dist.world:
            torch.set_rng_state(state["rng"][self.dist.rank].cpu())
            if state["cuda_rng"] and self.dist.device.type == "cuda":
                torch.cuda.set_rng_state(state["cuda_rng"][self.dist.rank].cpu(), self.dist.device)
        else:
            self.log(f"warning: the state was written by {len(state['rng'])} process(es), this run has "
                     f"{self.dist.world}: data order and random draws differ from an uninterrupted run")
        name = self.phases[min(self.phase, len(self.phases) - 1)][0]
        self.log(f"resumed from {self.state_path}: phase {name}, step {self.step}")
        return True

    # -------------------------------------------------------------------------------------------- data

    def _loader(self, dataset: Dataset, batch: int, seed: int, workers: int) -> Iterator[torch.Tensor]:
        sampler = StreamSampler(dataset, self.dist.rank, self.dist.world, seed, start=self.step * batch)
        loader = DataLoader(
            dataset, batch_size=batch, sampler=sampler, drop_last=True, num_workers=workers,
            pin_memory=self.dist.device.type == "cuda", generator=torch.Generator().manual_seed(seed),
            prefetch_factor=4 if workers else None, persistent_workers=False,
        )
        return iter(loader)

    def _use_feature_cache(self, steps: int) -> bool:
        mode = self.cfg.feature_cache
        if mode not in ("auto", "on", "off"):
            raise ValueError(f"--feature-cache must be auto, on or off, got {mode!r}")
        frames = self.folder.num_frames
        nbytes = frames * self.encoder.num_tokens * self.encoder.token_dim * 2
        if mode == "auto":
            return steps * self.cfg.batch_size2 * self.cfg.seq_len > frames and nbytes <= 4 << 30
        return mode == "on"

    @torch.no_grad()
    def _cache_tokens(self, videos: Sequence[int]) -> dict[int, torch.Tensor]:
        """Tokens of every frame of ``videos`` from the frozen encoder: {video: (T, L, D) float16 on CPU}."""
        self.encoder.eval()
        start, cache = time.perf_counter(), {}
        for v in videos:
            frames = torch.from_numpy(np.array(self.folder.frames(v))).permute(0, 3, 1, 2)
            parts = [self.encoder.features(chunk.to(self.dist.device)).half().cpu() for chunk in frames.split(256)]
            cache[v] = torch.cat(parts)
        mib = sum(t.numel() * 2 for t in cache.values()) / 2**20
        self.log(f"cached the encoder tokens of {sum(len(t) for t in cache.values())} frames ({mib:.0f} MiB float16) "
                 f"in {time.perf_counter() - start:.1f} s")
        return cache

    def _tokens_of(self, batch: torch.Tensor) -> torch.Tensor:
        """A batch from the stage-2 loader -> float32 tokens (B, T, L, D) on the device."""
        batch = batch.to(self.dist.device, non_blocking=True)
        if batch.dtype == torch.uint8:
            with torch.no_grad():
                return self.encoder.features(batch)
        return batch.float()

    # ------------------------------------------------------------------------------------------ updates

    def _update(self, module: nn.Module, opt: torch.optim.Optimizer, x: torch.Tensor, prefix: str) -> dict[str, float]:
        """One gradient step of ``module(x) -> (loss, metrics)``, gradients clipped at norm 100."""
        loss, metrics = module(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for group in opt.param_groups for p in group["params"]]
        metrics[f"{prefix}grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, GRAD_CLIP))
        opt.step()
        return metrics

    def _wrap(self, module: nn.Module) -> nn.Module:
        if self.dist.world == 1:
            return module
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.dist.device.index] if self.dist.device.type == "cuda" else None
        return DistributedDataParallel(module, device_ids=ids)

    def _set_mae_lr(self) -> float:
        lr = self.cfg.lr1 * min(1.0, (self.step + 1) / max(1, self.cfg.warmup))
        for group in self.opt_mae.param_groups:
            group["lr"] = lr
        return lr

    # --------------------------------------------------------------------------------------------- eval

    def _eval_frames(self) -> torch.Tensor:
        data = FrameDataset(self.folder, self.eval_ids)
        n = min(len(data), self.cfg.eval_batches * self.cfg.batch_size1)
        picks = np.random.default_rng(self.cfg.seed).choice(len(data), n, replace=False)
        return torch.stack([data[int(i)] for i in np.sort(picks)])

    def _eval_windows(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Fixed validation windows: (what stage 2 trains on: frames or cached tokens, frames of the first two)."""
        try:
            data = SequenceDataset(self.folder, self.cfg.seq_len, self.eval_ids)
        except ValueError:
            return None
        n = min(len(data), self.cfg.eval_batches * self.cfg.batch_size2)
        picks = np.sort(np.random.default_rng(self.cfg.seed + 1).choice(len(data), n, replace=False))
        frames = torch.stack([data[int(i)] for i in picks[:2]])
        if self._tokens is not None:
            return torch.stack([TokenWindows(data, self._tokens)[int(i)] for i in picks]), frames
        return torch.stack([data[int(i)] for i in picks]), frames

    @torch.no_grad()
    def evaluate(self, name: str, images: bool = True) -> dict[str, float]:
        """Validation losses of the trained parts (fixed frames, windows, masks and samples), and the PNGs."""
        devices = [self.dist.device] if self.dist.device.type == "cuda" else []
        metrics: dict[str, float] = {}
        modes = [(m, m.training) for m in (self.encoder, self.wm) if m is not None]
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(self.cfg.seed)
            self.encoder.eval()
            if name in ("mae", "joint"):
                frames = self._eval_frames()
                losses = [self.encoder.loss(b.to(self.dist.device), self.cfg.mask_ratio)[0].item()
                          for b in frames.split(self.cfg.batch_size1)]
                metrics["val_mae_loss"] = float(np.mean(losses))
                if images and self.dist.main:
                    self._mae_png(frames[:8])
            windows = self._eval_windows() if name in ("wm", "joint") else None
            if windows is not None:
                self.wm.eval()
                parts = [self._wm_eval(b) for b in windows[0].split(self.cfg.batch_size2)]
                metrics.update({k: float(np.mean([p[k] for p in parts])) for k in parts[0]})
                if images and self.dist.main:
                    self._open_loop_png(windows[1])
        for module, training in modes:
            module.train(training)
        return metrics

    def _wm_eval(self, batch: torch.Tensor) -> dict[str, float]:
        tokens = self._tokens_of(batch)
        _, m, _, _ = self.wm.loss(tokens, self.cfg.kl_balance, self.cfg.free_nats, self.cfg.kl_scale)
        out = {f"val_{k}": v for k, v in m.items()}
        errors = open_loop_errors(self.wm, tokens)
        out["val_open_loop_mse"] = errors.pop("sample")
        out.update({f"val_open_loop_mse_{k}": v for k, v in errors.items()})
        return out

    def _mae_png(self, frames: torch.Tensor) -> None:
        """Rows: input, masked input, reconstruction (visible patches pasted back), labelled."""
        from vmbrl3_sb3.nets.mae_image import mae_reconstruction

        self._save_png("mae_recon.png", mae_reconstruction(self.encoder, frames.to(self.dist.device),
                                                           self.cfg.mask_ratio))

    def _open_loop_png(self, windows: torch.Tensor) -> None:
        """Per window: observed frames, the decoder's view of their tokens, frames decoded from predicted tokens."""
        decode = self.encoder.decode
        tokens = self._tokens_of(windows)
        context = min(CONTEXT, tokens.shape[1] - 1)
        pred = self.wm.open_loop(tokens, context)
        cols = np.unique(np.linspace(0, tokens.shape[1] - 1, 12).round().astype(int))
        blank = np.zeros((1, *windows.shape[-2:], 3), np.uint8)
        rows = []
        for b in range(len(windows)):
            rows.append(to_uint8(windows[b, cols]))
            rows.append(to_uint8(decode(tokens[b, cols])))
            rows.append(np.concatenate([blank if c < context else to_uint8(decode(pred[b, c - context][None]))
                                        for c in cols]))
        self._save_png("open_loop.png", image_grid(rows))

    def _save_png(self, name: str, image: np.ndarray) -> None:
        write_png(self.log_dir / name, image)
        self.writer.add_image(name.removesuffix(".png"), image, self.total_step, dataformats="HWC")

    @property
    def total_step(self) -> int:
        return sum(steps for _, steps in self.phases[: self.phase]) + self.step

    # --------------------------------------------------------------------------------------------- loop

    def _should_stop(self, ran: int) -> bool:
        if self._stop.requested or (self.cfg.stop_after is not None and ran >= self.cfg.stop_after):
            return True
        if self.cfg.time_limit is None:
            return False
        stop = time.perf_counter() - self.started > 60 * self.cfg.time_limit
        if self.dist.world > 1:  # every rank must agree (clocks differ between processes)
            flag = torch.tensor([float(stop)], device=self.dist.device)
            dist.broadcast(flag, 0)
            stop = bool(flag.item())
        return stop

    def _run_phase(self, name: str, steps: int, ran: int) -> tuple[bool, int]:
        """Train phase ``name`` up to ``steps`` steps; returns (finished, steps run in this process)."""
        cfg = self.cfg
        train_mae = name in ("mae", "joint")
        train_wm = name in ("wm", "joint")
        mae = self._wrap(LossOf(self.encoder, "loss", mask_ratio=cfg.mask_ratio)) if train_mae else None
        wm = self._wrap(LossOf(self.wm, "loss", kl_balance=cfg.kl_balance, free_nats=cfg.free_nats,
                                kl_scale=cfg.kl_scale)) if train_wm else None
        frames_it = seq_it = None
        if train_mae:
            frames_it = self._loader(FrameDataset(self.folder, self.train_ids), cfg.batch_size1, cfg.seed, cfg.workers)
        if train_wm:
            windows = SequenceDataset(self.folder, cfg.seq_len, self.train_ids)
            if name == "wm" and self._use_feature_cache(steps):
                self._tokens = self._tokens or self._cache_tokens(sorted(set(windows.indices) | set(self.eval_ids)))
                seq_it = self._loader(TokenWindows(windows, self._tokens), cfg.batch_size2, cfg.seed + 1, 0)
            else:
                seq_it = self._loader(windows, cfg.batch_size2, cfg.seed + 1, cfg.workers)
        self.encoder.train(train_mae)
        if self.wm is not None:
            self.wm.train(train_wm)
        self.log(f"phase {name}: steps {self.step}/{steps} on {len(self.train_ids)} training videos "
                 f"({self.dist.world} process(es), {self.dist.device})")
        if self.step == 0:
            self.results[name] = {"val_init": self.evaluate(name, images=False)}
            self._log_metrics({f"{k}_init": v for k, v in self.results[name]["val_init"].items()}, "val", name)
        tick, tick_step, sums = time.perf_counter(), self.step, {}
        while self.step < steps:
            if self._should_stop(ran):
                self.save_state()
                self.log(f"stopped at {name} step {self.step} (state saved to {self.state_path}); rerun to resume")
                self._write_partial(name, steps)
                return False, ran
            metrics: dict[str, float] = {}
            if train_mae:
                metrics["mae_lr"] = self._set_mae_lr()
                metrics.update(self._update(mae, self.opt_mae, next(frames_it).to(self.dist.device), "mae_"))
            if train_wm:
                metrics.update(self._update(wm, self.opt_wm, self._tokens_of(next(seq_it)), "wm_"))
            self.step += 1
            ran += 1
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + v
            if self.step % cfg.log_every == 0 or self.step == steps:
                rate = (self.step - tick_step) / (time.perf_counter() - tick)
                means = {k: v / (self.step - tick_step) for k, v in sums.items()}
                self._log_metrics({**means, "steps_per_s": rate}, "train", name)
                tick, tick_step, sums = time.perf_counter(), self.step, {}
            if cfg.eval_every > 0 and self.step % cfg.eval_every == 0 and self.step < steps:
                self._log_metrics(self.evaluate(name), "val", name)
            if cfg.checkpoint_every > 0 and self.step % cfg.checkpoint_every == 0 and self.step < steps:
                self.save_state()
        final = self.evaluate(name)
        self._log_metrics(final, "val", name)
        self.results[name] = {**self.results.get(name, {}), "steps": steps, "val": final}
        return True, ran

    def _log_metrics(self, metrics: dict[str, float], kind: str, name: str = "") -> None:
        if not self.dist.main or not metrics:
            return
        for k, v in metrics.items():
            self.writer.add_scalar(f"{kind}/{k}", v, self.total_step)
        self.writer.flush()
        text = " ".join(f"{k} {v:.4g}" for k, v in metrics.items())
        self.log(f"[{name or kind}] step {self.step} {kind}: {text}")

    def run(self) -> Path | None:
        """Train every phase not yet done, then write ``out``. Returns ``out``, or None when stopped early."""
        self.load_state()
        if self.done:
            self.log(f"{self.out} is already complete (state {self.state_path}); pass --no-resume to train again")
            return self.out
        ran = 0
        # First Ctrl-C / SIGTERM (single process): stop cleanly after the current step, state saved; a second aborts.
        with self._stop if self.dist.world == 1 else contextlib.nullcontext():
            while self.phase < len(self.phases):
                name, steps = self.phases[self.phase]
                if self.step == 0 and ran > 0 and self._should_stop(ran):  # at a stage boundary
                    self.save_state()
                    self.log(f"stopped before phase {name} (state saved to {self.state_path}); rerun to resume")
                    self._write_partial(name, steps)
                    self._end_if_signalled()
                    return None
                finished, ran = self._run_phase(name, steps, ran)
                if not finished:
                    self._end_if_signalled()
                    return None
                self.phase, self.step = self.phase + 1, 0
                self.save_state()
        self.done = True
        self._finish()
        self.save_state()
        return self.out

    def _end_if_signalled(self) -> None:
        """After a stop with the state saved: a stop asked by Ctrl-C / SIGTERM ends the command with it (exit code
        130 / 143), so that ``vmbrl3 pretrain ... && vmbrl3 train ...`` does not go on without the checkpoint."""
        if self._stop.requested:
            self._stop.stop()

    def _info(self) -> dict[str, Any]:
        cfg = self.cfg
        stages = dict(self.init_info.get("stages", {}))
        stage1 = {"mask_ratio": cfg.mask_ratio, "batch_size_frames": cfg.batch_size1, "lr": cfg.lr1,
                  "warmup": cfg.warmup}
        stage2 = {"seq_len": cfg.seq_len, "batch_size_sequences": cfg.batch_size2, "lr": cfg.lr2,
                  "kl_balance": cfg.kl_balance, "free_nats": cfg.free_nats, "kl_scale": cfg.kl_scale}
        for name, res in self.results.items():
            key, settings = {"mae": ("1", stage1), "wm": ("2", stage2), "joint": ("1+2", {**stage1, **stage2})}[name]
            stages[key] = {**res, **settings, "encoder": cfg.encoder}
        val = {k: v for res in stages.values() for k, v in res.get("val", {}).items()}
        data = self.folder.describe()
        data["split"] = {"val_fraction": cfg.val_fraction, "seed": cfg.seed, "train_videos": len(self.train_ids),
                         "val_videos": len(self.val_ids),
                         "val_frames": int(sum(self.folder.videos[i].length for i in self.val_ids))}
        info = {
            "stages": stages, "val": val, "data": data, "command": cfg.command, "world_size": self.dist.world,
            "device": str(self.dist.device), "train_seconds": round(time.perf_counter() - self.started, 1),
            "torch": torch.__version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "args": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "command"},
        }
        if self.init_info:
            info["init"] = {k: self.init_info[k] for k in ("path", "data")}
        return info

    def _write_partial(self, name: str, steps: int) -> None:
        """At a stop before the end: the weights so far as a loadable checkpoint beside ``out`` (``out`` itself is
        written only when every phase is done), its ``info["partial"]`` saying how far it got. A stop in stage 1
        leaves the task-agnostic model out: it has not trained yet."""
        if not self.dist.main:
            return
        wm = None if name == "mae" else self.wm
        info = {**self._info(), "partial": {"phase": name, "step": self.step, "steps": steps,
                                            "total_step": self.total_step}}
        save_pretrained(self.partial_path, self.encoder, wm, model_config(self.cfg.size, self.encoder, wm), info)
        self.log(f"wrote the weights so far to {self.partial_path} ({name} step {self.step} of {steps}; "
                 f"{self.out} comes when every phase is done)")

    def _finish(self) -> None:
        if self.cfg.debug_dump:
            path = Path(self.cfg.debug_dump) / f"rank{self.dist.rank}.json"
            record = {"rank": self.dist.rank, "hash": _param_hash(self.encoder, self.wm), "step": self.total_step}
            atomic_write_bytes(path, json.dumps(record).encode())
        if not self.dist.main:
            return
        config = model_config(self.cfg.size, self.encoder, self.wm)
        save_pretrained(self.out, self.encoder, self.wm, config, self._info())
        self.partial_path.unlink(missing_ok=True)
        self.log(f"wrote {self.out}")
        if self._writer is not None:
            self._writer.close()


def pretrain(config: PretrainConfig) -> Path | None:
    """Run (or resume) pre-training; returns the written checkpoint, or None when stopped before the end."""
    trainer = Pretrainer(resolve_config(config))
    distributed = trainer.dist.world > 1
    try:
        out = trainer.run()
        if distributed:  # every rank leaves together: rank 0 may still be writing the checkpoint
            dist.barrier()
        return out
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()


def run_pretrain(args: argparse.Namespace, argv: Sequence[str] | None = None) -> Path | None:
    """Run ``vmbrl3 pretrain`` from parsed arguments; ``argv`` (default: this process's) is recorded in ``info``."""
    return pretrain(config_from_args(args, argv))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="vmbrl3 pretrain", description="Pre-train the encoder (stage 1) and the action-free world model "
        "(stage 2) on videos. Runs under torchrun for DDP.",
    )
    add_pretrain_arguments(parser)
    try:
        run_pretrain(parser.parse_args(argv), argv)
    except (ValueError, FileNotFoundError) as err:
        parser.exit(2, f"vmbrl3 pretrain: error: {err}\n")
    except KeyboardInterrupt as err:
        terminated = isinstance(err, Terminated)
        parser.exit(143 if terminated else 130, f"vmbrl3 pretrain: {'terminated' if terminated else 'interrupted'}\n")


if __name__ == "__main__":
    main()


__all__ = ["Pretrainer", "main", "pretrain", "run_pretrain"]
