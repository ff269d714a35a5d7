"""Meta-world v3 tasks as pixel envs (the MWM/APV conventions: ``corner2``, 500 frames, repeat 2)."""

from __future__ import annotations

from typing import Any

from wrappers.rendering import prepare_simulator

prepare_simulator()  # triton and MUJOCO_GL before Meta-world loads MuJoCo (and its renderer Mesa)

import gymnasium as gym  # noqa: E402
import metaworld  # noqa: E402, F401  (registers the Meta-World/* ids)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from wrappers.common import PixelEnv, unknown  # noqa: E402
from wrappers.ids import METAWORLD_TASKS  # noqa: E402


def make_cameras_upright(model: Any, data: Any) -> list[str]:
    """Roll every camera that looks upside down by 180 degrees about its optical axis.

    Meta-world 3.1's ``corner`` cameras have their image "up" pointing at the floor, so their frames
    come out rotated by 180 degrees. Rolling the camera gives exactly the frame rotated back, at no
    cost per frame, for every renderer of ``model``. Cameras looking straight down keep their roll.

    :param model: a ``mujoco.MjModel`` (changed in place).
    :param data: its ``mujoco.MjData`` with current camera poses (after ``mj_forward``).

    :return: The names of the cameras that were rolled.
    """
    rolled = []
    half_turn = np.array([0.0, 0.0, 0.0, 1.0])  # 180 degrees about the camera's z (optical) axis
    for i in range(model.ncam):
        up = data.cam_xmat[i].reshape(3, 3)[:, 1]  # the camera's y axis: image "up", in world frame
        if up[2] < 0:
            mujoco.mju_mulQuat(model.cam_quat[i], model.cam_quat[i].copy(), half_turn)
            rolled.append(model.camera(i).name)
    mujoco.mj_forward(model, data)
    return rolled


class MetaWorldPixelEnv(PixelEnv):
    """A Meta-world v3 task (``gym.make('Meta-World/MT1', ...)`` underneath) seen through a camera.

    Observations are upright ``(size, size, 3)`` uint8 frames, actions ``Box(-1, 1, (4,))``. One step
    repeats the action ``action_repeat`` times and sums the rewards; ``truncated`` is set after
    ``time_limit`` frames. ``info["success"]`` (bool) is whether any frame of the step succeeded,
    ``info["state"]`` Meta-world's 39-number observation (what ``metaworld.policies`` take).
    Every reset draws a new goal position; ``reset(seed=s)`` makes that draw reproducible.
    ``sim`` is the Meta-world env underneath (``sim.model``, ``sim.data``: MuJoCo).

    :param task: Meta-world task without ``-v3``, e.g. ``"drawer-open"`` (see :data:`METAWORLD_TASKS`).
    :param size: observation height and width.
    :param camera: camera name: corner, corner2, corner3, corner4, topview, behindGripper, gripperPOV.
    :param action_repeat: frames per agent step.
    :param time_limit: frames per episode.
    :param fast_render: render observations without shadows, reflections and anti-aliasing.
    :param render_mode: ``"rgb_array"`` to get ``render_size`` frames from :meth:`render`.
    :param render_size: frame size of :meth:`render`.
    """

    def __init__(
        self,
        task: str,
        size: int = 64,
        camera: str = "corner2",
        action_repeat: int = 2,
        time_limit: int = 500,
        fast_render: bool = True,
        render_mode: str | None = None,
        render_size: int = 256,
    ) -> None:
        if task not in METAWORLD_TASKS:
            raise unknown("Meta-world task", task, METAWORLD_TASKS, " (ids are 'MW-<task>')")
        # seed=0 only fixes MT1's list of 50 goals (and keeps it off NumPy's global RNG); the goals
        # used here are drawn afresh at every reset from the seeded RNG below.
        self._mt1 = gym.make(
            "Meta-World/MT1", env_name=f"{task}-v3", seed=0, render_mode="rgb_array", camera_name=camera,
            width=size, height=size, disable_env_checker=True,
        )
        sim = self._mt1.unwrapped
        sim.set_task(self._mt1.get_wrapper_attr("tasks")[0])  # goal-observable, 39-number state
        sim._freeze_rand_vec, sim.seeded_rand_vec = False, True  # new goal per reset, from sim.np_random
        # Meta-world raises when stepped past its own limit (500 frames): align it with ours.
        sim.max_path_length = time_limit
        self.sim = sim
        self.model, self.data = sim.model, sim.data
        cameras = [self.model.camera(i).name for i in range(self.model.ncam)]
        if camera not in cameras:
            self._mt1.close()
            raise unknown("Meta-world camera", camera, cameras)
        self.rolled_cameras = make_cameras_upright(self.model, self.data)
        super().__init__(
            action_dim=sim.action_space.shape[0],
            camera=camera,
            size=size,
            action_repeat=action_repeat,
            time_limit=time_limit,
            fast_render=fast_render,
            render_mode=render_mode,
            render_size=render_size,
            frame_rate=1.0 / sim.dt,
        )
        self.task = task
        self._episode_success = False

    def _reset_sim(self, seed: int) -> dict[str, Any]:
        # Meta-world ignores reset(seed=...): its RNG (goal and object positions) is seeded by seed().
        self.sim.seed(seed)
        self._last_state, _ = self.sim.reset()
        self._episode_success = False
        return {"success": False, "is_success": False}

    def _step_sim(self, action: np.ndarray) -> tuple[float, bool, dict[str, Any]]:
        self._last_state, reward, _, _, info = self.sim.step(action.astype(np.float32))
        return float(reward), False, {**info, "success": bool(info["success"])}

    def _state(self) -> np.ndarray:
        return self._last_state

    def _merge_info(self, infos: list[dict[str, Any]]) -> dict[str, Any]:
        success = any(info["success"] for info in infos)
        self._episode_success = self._episode_success or success
        return {**infos[-1], "success": success, "is_success": self._episode_success}

    def close(self) -> None:
        """Free the render contexts and the Meta-world env."""
        super().close()
        self._mt1.close()
