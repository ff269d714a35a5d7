"""What feeds pre-training: the process group (torchrun / DDP) and resumable streams of frames and windows.

Each rank draws its own shuffled share of the dataset (:class:`StreamSampler`); the stream is a function of the
seed alone, so a resumed run skips what it already drew and sees exactly the batches the uninterrupted run
would have. Stage 2 with a frozen encoder reads windows of cached tokens (:class:`TokenWindows`) instead of
frames. Used by :mod:`vmbrl3_sb3.pretraining.pretrain`.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset, DistributedSampler, Sampler

from vmbrl3_sb3.pretraining.data import SequenceDataset


@dataclass
class Dist:
    """This process' place in the process group (rank 0 of 1 without torchrun) and its device."""

    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        """Whether this is rank 0, the one that logs and writes."""
        return self.rank == 0


def setup_distributed(device: str) -> Dist:
    """Join the process group when started by torchrun (gloo on CPU, nccl on CUDA); pick the device."""
    world, rank, local = (int(os.environ.get(k, d)) for k, d in (("WORLD_SIZE", 1), ("RANK", 0), ("LOCAL_RANK", 0)))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", local if world > 1 else torch.cuda.current_device())
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(rank, world, dev)


class StreamSampler(Sampler[int]):
    """An endless stream of dataset indices: shuffled epochs of a ``DistributedSampler`` back to back.

    This rank's stream is a function of ``seed`` alone; ``start`` skips that many indices, so a resumed run
    draws exactly the batches the uninterrupted run would have drawn.
    """

    def __init__(self, dataset: Dataset, rank: int, world: int, seed: int, start: int = 0) -> None:
        self.inner = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=seed)
        self.start = start

    def __iter__(self) -> Iterator[int]:
        epoch, skip = divmod(self.start, len(self.inner))
        while True:
            self.inner.set_epoch(epoch)
            yield from itertools.islice(iter(self.inner), skip, None)
            epoch, skip = epoch + 1, 0


class TokenWindows(Dataset):
    """Windows of cached encoder tokens: item k -> (T, L, D) float16, the tokens of ``windows[k]``'s frames."""

    def __init__(self, windows: SequenceDataset, tokens: dict[int, torch.Tensor]) -> None:
        self.windows, self.tokens = windows, tokens

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, item: int) -> torch.Tensor:
        video, t = self.windows.locate(item)
        return self.tokens[video][t : t + self.windows.seq_len]


class LossOf(nn.Module):
    """Calls ``module.<method>(x, ...)`` as ``forward``, so DDP can wrap a loss that is not a forward pass."""

    def __init__(self, module: nn.Module, method: str, **kwargs: Any) -> None:
        super().__init__()
        self.module, self.method, self.kwargs = module, method, kwargs

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        loss, metrics, *_ = getattr(self.module, self.method)(x, **self.kwargs)
        return loss, metrics
