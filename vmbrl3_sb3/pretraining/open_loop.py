"""The task-agnostic model's open-loop prediction against copying the last frame: the one definition that
``vmbrl3 pretrain``'s validation and ``benchmarks/open_loop.py`` report.

After ``CONTEXT`` observed frames the prior predicts ``HORIZON`` more without seeing them. Each error is a token
MSE over (B, HORIZON, L, D), for: a sample of the prior (averaged over ``samples`` draws), the prior's mode, the
predictive mean (the mean of the draws: a stochastic model's point prediction; a sample's error carries the
prior's spread on top of the future's), copying the last context frame, the bar that a model of videos whose
consecutive frames barely differ must clear, and the posterior's reconstruction of the same frames when it sees
them: the floor of the prior's error, since a prediction decodes through the same representation.
"""

from __future__ import annotations

import torch

from vmbrl3_sb3.agent.world_model import TaskAgnosticModel

CONTEXT, HORIZON = 5, 15
#: Prior draws averaged into the predictive mean.
SAMPLES = 8


@torch.no_grad()
def open_loop_step_errors(model: TaskAgnosticModel, tokens: torch.Tensor, samples: int = SAMPLES,
                          context: int = CONTEXT, horizon: int = HORIZON) -> dict[str, torch.Tensor]:
    """Each window's token MSE at each predicted step (B, H) of the point predictions on windows ``tokens``
    (B, T, L, D): keys ``sample`` (averaged over ``samples`` draws), ``mode``, ``mean``, ``copy_last``,
    ``posterior``. Windows shorter than ``context + horizon`` predict what is left after ``min(context, T - 1)``
    frames."""
    tokens = tokens[:, : context + horizon]
    context = min(context, tokens.shape[1] - 1)
    target = tokens[:, context:]
    batch = tokens.shape[0]
    draws = model.open_loop(tokens.repeat(samples, 1, 1, 1), context).unflatten(0, (samples, batch))
    mode = model.open_loop(tokens, context, deterministic=True)
    copy = tokens[:, context - 1 : context]
    seen = model.representation(model.observe(tokens)[0].feat())[:, context:]

    def mse(pred: torch.Tensor) -> torch.Tensor:
        return (pred - target).pow(2).flatten(2).mean(2)

    return {
        "sample": (draws - target).pow(2).mean(0).flatten(2).mean(2),
        "mode": mse(mode),
        "mean": mse(draws.mean(0)),
        "copy_last": mse(copy.expand_as(target)),
        "posterior": mse(seen),
    }


def open_loop_window_errors(model: TaskAgnosticModel, tokens: torch.Tensor, samples: int = SAMPLES,
                            context: int = CONTEXT, horizon: int = HORIZON) -> dict[str, torch.Tensor]:
    """Each window's token MSE (B,) over its predicted steps: :func:`open_loop_step_errors` averaged over H."""
    return {key: value.mean(1) for key, value in open_loop_step_errors(model, tokens, samples, context,
                                                                       horizon).items()}


def open_loop_errors(model: TaskAgnosticModel, tokens: torch.Tensor, samples: int = SAMPLES,
                     context: int = CONTEXT, horizon: int = HORIZON) -> dict[str, float]:
    """The errors of :func:`open_loop_window_errors` averaged over the windows (all windows weigh the same)."""
    errors = open_loop_window_errors(model, tokens, samples, context, horizon)
    return {key: value.mean().item() for key, value in errors.items()}
