"""DeepMind Control Suite tasks as pixel envs (the DreamerV2 ``dmc_vision`` conventions)."""

from __future__ import annotations

from typing import Any

from wrappers.rendering import prepare_simulator

prepare_simulator()  # triton and MUJOCO_GL before dm_control loads MuJoCo and Mesa

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402
from dm_control.rl.control import PhysicsError, flatten_observation  # noqa: E402
from dm_control.suite import quadruped  # noqa: E402

from wrappers.common import PixelEnv, unknown  # noqa: E402

DEFAULT_CAMERAS = {"quadruped": 2}
"""Cameras that differ from the default camera 0 (as DreamerV2)."""

_UNBOUNDED = 1e6  # lqr's action bounds are +-1e10, i.e. "unbounded": such actions pass through unscaled


def _get_sensor_names(self: quadruped.Physics, *sensor_types: int) -> list[str]:
    """``quadruped.Physics._get_sensor_names`` without ``np.in1d`` (removed in NumPy 2.4)."""
    try:
        return self._sensor_types_to_names[sensor_types]
    except KeyError:
        [sensor_ids] = np.where(np.isin(self.model.sensor_type, sensor_types))
        names = [self.model.id2name(i, "sensor") for i in sensor_ids]
        self._sensor_types_to_names[sensor_types] = names
        return names


if not hasattr(np, "in1d"):  # dm-control 1.0.28 (pinned: newer ones need a newer mujoco) still calls it
    quadruped.Physics._get_sensor_names = _get_sensor_names


class DMCPixelEnv(PixelEnv):
    """A ``dm_control.suite`` task seen through a camera.

    Observations are ``(size, size, 3)`` uint8 frames, actions ``Box(-1, 1)`` (rescaled to the
    task's bounds). One step repeats the action ``action_repeat`` times and sums the rewards;
    ``truncated`` is set after ``time_limit`` frames (dm_control control steps). ``info["state"]``
    is dm_control's flattened observation (float64) and ``info["frames"]`` the frames so far.

    :param domain: suite domain, e.g. ``"cheetah"``.
    :param task: task of the domain, e.g. ``"run"``.
    :param size: observation height and width.
    :param camera: camera id; ``None`` is the domain's default (2 for quadruped, else 0).
    :param action_repeat: frames per agent step.
    :param time_limit: frames per episode (1000 frames = 500 agent steps at repeat 2).
    :param fast_render: render observations without shadows, reflections and anti-aliasing.
    :param render_mode: ``"rgb_array"`` to get ``render_size`` frames from :meth:`render`.
    :param render_size: frame size of :meth:`render`.
    """

    def __init__(
        self,
        domain: str,
        task: str,
        size: int = 64,
        camera: int | None = None,
        action_repeat: int = 2,
        time_limit: int = 1000,
        fast_render: bool = True,
        render_mode: str | None = None,
        render_size: int = 256,
    ) -> None:
        if (domain, task) not in suite.ALL_TASKS:
            valid = [f"{d}-{t}" for d, t in suite.ALL_TASKS]
            raise unknown("dm_control task", f"{domain}-{task}", valid, " (ids are 'DMC-<domain>-<task>')")
        # dm_control's own time limit is switched off: the frame limit here truncates instead.
        self._env = suite.load(
            domain, task, task_kwargs={"time_limit": float("inf")}, environment_kwargs={"flat_observation": True}
        )
        physics = self._env.physics
        self.model, self.data = physics.model.ptr, physics.data.ptr
        self.sub_steps: int = round(self._env.control_timestep() / physics.timestep())
        """MuJoCo steps per frame (dm_control's ``n_sub_steps``)."""
        self._legacy_euler = physics.legacy_step and physics.model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4
        self._warnings = physics.data.ptr.warning.number  # MuJoCo's warning counters (a live view)
        spec = self._env.action_spec()
        bounded = np.isfinite(spec.minimum) & np.isfinite(spec.maximum) & (np.abs(spec.maximum) < _UNBOUNDED)
        self._scale = np.where(bounded, (spec.maximum - spec.minimum) / 2, 1.0)
        self._offset = np.where(bounded, (spec.maximum + spec.minimum) / 2, 0.0)
        super().__init__(
            action_dim=spec.shape[0],
            camera=DEFAULT_CAMERAS.get(domain, 0) if camera is None else camera,
            size=size,
            action_repeat=action_repeat,
            time_limit=time_limit,
            fast_render=fast_render,
            render_mode=render_mode,
            render_size=render_size,
            frame_rate=1.0 / self._env.control_timestep(),
        )
        self.domain, self.task = domain, task

    @property
    def physics(self) -> Any:
        """The dm_control ``Physics`` of the task."""
        return self._env.physics

    def _reset_sim(self, seed: int) -> dict[str, Any]:
        self._env.task.random.seed(seed)  # the RandomState that initialize_episode draws from
        self._env.reset()
        return {}

    def _sim_action(self, action: np.ndarray) -> np.ndarray:
        return action * self._scale + self._offset  # [-1, 1] to the task's bounds

    def _step_sim(self, action: np.ndarray) -> tuple[float, bool, dict[str, Any]]:
        # control.Environment.step without its per-frame observation: only the last frame's is used.
        task, physics = self._env.task, self._env.physics
        task.before_step(action, physics)
        self._physics_step()
        task.after_step(physics)
        return float(task.get_reward(physics)), task.get_termination(physics) is not None, {}

    def _physics_step(self) -> None:
        """dm_control's ``Physics.step(sub_steps)`` without its per-call Python overhead (~5% of an agent step).

        The same MuJoCo calls in the same order (the legacy step: ``mj_step2``, then ``mj_step1`` so that
        sensors and rewards see the new state), and the same ``PhysicsError`` when MuJoCo raised a new
        warning (an unstable simulation). RK4 models and non-legacy physics go through dm_control itself.
        """
        if not self._legacy_euler:
            self._env.physics.step(self.sub_steps)
            return
        warnings = self._warnings
        before = warnings.copy()
        mujoco.mj_step2(self.model, self.data)
        if self.sub_steps > 1:
            mujoco.mj_step(self.model, self.data, self.sub_steps - 1)
        mujoco.mj_step1(self.model, self.data)
        new = warnings > before
        if new.any():
            names = [name for name, flag in zip(mujoco.mjtWarning.__members__, new, strict=False) if flag]
            raise PhysicsError(f"Physics state is invalid. Warning(s) raised: {', '.join(names)}")

    def _state(self) -> np.ndarray:
        observation = flatten_observation(self._env.task.get_observation(self._env.physics))
        return observation["observations"].astype(np.float64)
