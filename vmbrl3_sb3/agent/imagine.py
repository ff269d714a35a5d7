"""The imagination strip: what the world model predicts, open loop, beside what the env showed.

The agent acts in the env for ``context + horizon`` steps, recording frames and actions. The first
``context`` frames are filtered by the world model (``WorldModel.observe``); from the last posterior state
the task-conditional prior rolls forward with the recorded actions (``rssm.imagine_step``), its
representation predictor gives the tokens of each imagined frame, and the encoder's decoder
(``encoder.decode``) turns them into pixels. Rows, as Dreamer's: truth (the observed frames), model (its
reconstruction of the context frames, then its imagined frames) and error ((model - truth + 1) / 2: gray is
exact); frame indices above, a red line where imagination starts.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from vmbrl3_sb3.common.images import labeled_grid, to_uint8
from vmbrl3_sb3.nets.rssm import State


def rollout(model: Any, env: gym.Env, steps: int, seed: int | None = 0,
            deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Act for ``steps`` steps: frames (T, H, W, 3) uint8 seen before each action, actions (T, A) in [-1, 1]."""
    obs, _ = env.reset(seed=seed)
    frames, actions, state = [], [], None
    for t in range(steps):
        frames.append(np.asarray(obs))
        action, state = model.predict(obs, state, np.array([t == 0]), deterministic=deterministic)
        actions.append(model.policy.scale_action(np.asarray(action, dtype=np.float32).reshape(1, -1))[0])
        obs, _, terminated, truncated, _ = env.step(action)
        if (terminated or truncated) and t < steps - 1:
            raise ValueError(f"the episode ended after {t + 1} steps, before the {steps} steps of the strip; "
                             "lower --context/--horizon")
    return np.stack(frames), np.stack(actions).astype(np.float32)


def _channel_first(frames: np.ndarray) -> np.ndarray:
    return frames if frames.shape[1] == 3 else frames.transpose(0, 3, 1, 2)


def _channel_last(frames: np.ndarray) -> np.ndarray:
    return frames if frames.shape[-1] == 3 else frames.transpose(0, 2, 3, 1)


@torch.no_grad()
def imagine(model: Any, frames: np.ndarray, actions: np.ndarray, context: int) -> np.ndarray:
    """Model frames (T, H, W, 3) uint8: reconstructions of the first ``context``, then the open-loop prediction.

    :param frames: (T, H, W, 3) or (T, 3, H, W) uint8 frames, frame t seen before action t.
    :param actions: (T, A) actions in [-1, 1], action t taken after frame t.
    """
    policy = model.policy
    policy.set_training_mode(False)
    steps = len(frames)
    if not 1 <= context < steps:
        raise ValueError(f"context must be in [1, {steps - 1}] for {steps} frames, got {context}")
    device = policy.device
    obs = torch.as_tensor(_channel_first(frames), device=device)[None]
    tokens = policy.encoder.features(obs)
    prev = torch.zeros(1, steps, actions.shape[-1], device=device)
    prev[0, 1:] = torch.as_tensor(actions[:-1], device=device)
    wm = policy.world_model
    task_conditional = wm.task_conditional
    posterior = wm.observe(tokens[:, :context], prev[:, :context], frozen=True).states
    state = State(posterior.deter[:, -1], posterior.stoch[:, -1])
    feats = []
    for t in range(context, steps):
        state = task_conditional.rssm.imagine_step(state, prev[:, t])
        feats.append(state.feat())
    predict = task_conditional.representation
    predicted = torch.cat([predict(posterior.feat()), predict(torch.stack(feats, 1))], 1)
    images = policy.encoder.decode(predicted[0])
    return to_uint8(images)


def error_frames(truth: np.ndarray, model: np.ndarray) -> np.ndarray:
    """Dreamer's error row: (model - truth + 1) / 2 per pixel, so mid-gray is no error, brighter is too bright."""
    diff = model.astype(np.int16) - truth.astype(np.int16)
    return ((diff + 255) // 2).astype(np.uint8)


def make_strip(observed: np.ndarray, imagined: np.ndarray, context: int) -> np.ndarray:
    """Dreamer's three labelled rows, truth / model / error, frame indices above, a red line where imagination
    starts: (HEADER + 3 H + pads, LABEL + T W + pads, 3) uint8 (see :func:`vmbrl3_sb3.common.images.labeled_grid`)."""
    observed, imagined = _channel_last(observed), _channel_last(imagined)
    steps = len(observed)
    return labeled_grid(
        [observed, imagined, error_frames(observed, imagined)],
        ["truth", "model", "error\ngray = 0"],
        col_labels=[str(t) for t in range(steps)],
        spans=[(0, context, "context (filtered)"), (context, steps, "imagined open loop from the actions")],
        divider=context,
    )


def imagination_strip(
    model: Any, env: gym.Env, context: int = 5, horizon: int = 15, seed: int | None = 0
) -> np.ndarray:
    """Run ``model`` in ``env``; the labelled strip (:func:`make_strip`) of its ``context + horizon`` frames."""
    if context < 1 or horizon < 1:
        raise ValueError(f"--context and --horizon must be positive, got {context} and {horizon}")
    devices = [model.device] if model.device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):  # seeded here, and training's random streams left as they were
        torch.manual_seed(0 if seed is None else seed)
        frames, actions = rollout(model, env, context + horizon, seed=seed)
        return make_strip(frames, imagine(model, frames, actions, context), context)


__all__ = ["error_frames", "imagination_strip", "imagine", "make_strip", "rollout"]
