"""Numerical health of training: a NaN or inf never reaches the weights.

:class:`NumericalGuard` checks each part's loss and gradient norm before its optimizer steps. A
non-finite one skips that step (gradients zeroed, optimizer state untouched), is logged with the part
it came from, and after ``max_consecutive`` bad updates in a row :meth:`NumericalGuard.end_update`
raises :class:`NonFiniteError`, leaving the weights (and any checkpoint on disk) at the last good update.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor

LOG = logging.getLogger(__name__)

__all__ = ["NonFiniteError", "NumericalGuard"]


class NonFiniteError(FloatingPointError):
    """Training stopped: too many updates in a row had a NaN or inf loss or gradient."""


class NumericalGuard:
    """Skips optimizer steps on non-finite losses or gradients and stops a run that keeps producing them.

    :param max_consecutive: bad updates in a row that stop the run (``end_update`` raises).
    """

    def __init__(self, max_consecutive: int = 5) -> None:
        if max_consecutive < 1:
            raise ValueError(f"max_consecutive must be >= 1, got {max_consecutive}")
        self.max_consecutive = max_consecutive
        self.updates = 0
        self.consecutive = 0
        self.total_skips = 0
        self.skips: Counter[str] = Counter()
        self._streak: Counter[str] = Counter()
        self._this_update: list[str] = []
        self._last_reason = ""

    def check_loss(self, part: str, loss: Tensor) -> bool:
        """True when every element of ``loss`` is finite (one host sync)."""
        return bool(torch.isfinite(loss.detach()).all())

    def check_grads(self, part: str, params: Iterable[Tensor]) -> bool:
        """True when the total gradient norm of ``params`` is finite (one host sync; no grads is finite)."""
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return True
        norms = torch.stack([torch.linalg.vector_norm(g.detach().float()) for g in grads])
        return math.isfinite(float(torch.linalg.vector_norm(norms)))

    def skipped(self, part: str, reason: str = "non-finite values") -> None:
        """Record that ``part`` skipped its optimizer step in this update, and log it."""
        self.total_skips += 1
        self.skips[part] += 1
        self._this_update.append(part)
        self._last_reason = f"{part}: {reason}"
        LOG.warning(
            "%s: %s at update %d; skipped its optimizer step (%d bad update(s) in a row before this one)",
            part, reason, self.updates, self.consecutive,
        )

    def step(
        self,
        part: str,
        optimizer: torch.optim.Optimizer,
        loss: Tensor,
        params: Iterable[Tensor],
        clip: float | None,
        *,
        inputs_only: bool = False,
    ) -> float:
        """Zero, backprop, clip and step ``optimizer`` unless the loss or the gradient norm is not finite.

        On a non-finite value the gradients are zeroed (set to None), the optimizer does not step (its
        state and the weights stay bit-identical) and the skip is recorded for ``part``. One host sync.

        :param inputs_only: backprop into ``params`` only (``loss.backward(inputs=params)``).
        :return: the gradient norm before clipping (nan or inf when skipped for it).
        """
        params = [p for p in params if p.requires_grad]
        optimizer.zero_grad(set_to_none=True)
        if inputs_only:
            loss.backward(inputs=params)
        else:
            loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(params, math.inf if clip is None else clip)
        loss_value, norm_value = torch.stack([loss.detach().float().reshape(()), norm.float().to(loss.device)]).tolist()
        if math.isfinite(loss_value) and math.isfinite(norm_value):
            optimizer.step()
            return norm_value
        optimizer.zero_grad(set_to_none=True)
        reason = f"loss {loss_value}" if not math.isfinite(loss_value) else f"gradient norm {norm_value}"
        self.skipped(part, reason)
        return norm_value

    def end_update(self, logger: Any = None) -> None:
        """Close one update: count bad updates in a row, log the counters, raise after too many.

        :param logger: an SB3 logger; records ``train/nonfinite_skips`` and ``train/nonfinite_skips_<part>``.
        :raises NonFiniteError: after ``max_consecutive`` bad updates in a row.
        """
        self.updates += 1
        if self._this_update:
            self.consecutive += 1
            self._streak.update(self._this_update)
        else:
            self.consecutive = 0
            self._streak.clear()
        self._this_update = []
        if logger is not None:
            logger.record("train/nonfinite_skips", self.total_skips)
            for part, count in self.skips.items():
                logger.record(f"train/nonfinite_skips_{part}", count)
        if self.consecutive >= self.max_consecutive:
            parts = ", ".join(f"{part} x{count}" for part, count in self._streak.most_common())
            raise NonFiniteError(
                f"training stopped: {self.consecutive} updates in a row had a NaN or inf loss or gradient "
                f"(skipped steps: {parts}; last: {self._last_reason}). The weights are those of the last good "
                "update and no bad step reached them or a checkpoint. Try a lower learning rate "
                "(learning_rate, actor_lr, critic_lr, encoder_lr), a smaller grad_clip, and check the "
                "environment's rewards and observations for huge or non-finite values."
            )
