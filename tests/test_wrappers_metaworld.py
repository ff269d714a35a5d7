"""The Meta-world pixel env: spaces, seeding, scripted success, upright frames, frame limit."""

import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from metaworld.policies import ENV_POLICY_MAP

import wrappers
from wrappers.metaworld_env import make_cameras_upright


@pytest.fixture(scope="module")
def drawer():
    env = wrappers.make("MW-drawer-open")
    yield env
    env.close()


def mean_rows(renderer, data, camera):
    """Mean image row of the table's pixels and of the gripper's, from a segmentation render."""
    model = renderer.model
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera=camera)
    segments = renderer.render()
    renderer.disable_segmentation_rendering()
    rows = np.broadcast_to(np.arange(segments.shape[0])[:, None], segments.shape[:2])
    geoms = segments[..., 1] == mujoco.mjtObj.mjOBJ_GEOM
    bodies = np.array([model.body(model.geom_bodyid[g]).name for g in range(model.ngeom)])[segments[..., 0]]
    table = geoms & (bodies == "tablelink")
    gripper = geoms & np.isin(bodies, ["hand", "rightclaw", "leftclaw", "rightpad", "leftpad"])
    assert table.any() and gripper.any()
    return rows[table].mean(), rows[gripper].mean()


def test_check_env_passes_without_observation_warnings():
    env = gym.make("MW-drawer-open")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert not [w for w in caught if "observation" in str(w.message).lower()], [str(w.message) for w in caught]


def test_spaces_and_info(drawer):
    assert drawer.observation_space == gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    assert drawer.action_space == gym.spaces.Box(-1, 1, (4,), np.float32)
    obs, info = drawer.reset(seed=0)
    assert obs.dtype == np.uint8 and info["frames"] == 0 and info["success"] is False
    assert info["state"].shape == (39,) and info["state"].dtype == np.float64
    obs, reward, terminated, truncated, info = drawer.step(np.zeros(4))
    assert info["frames"] == 2 and isinstance(info["success"], bool) and not terminated and not truncated
    assert "MW-drawer-open" in wrappers.MW_IDS and "drawer-open" in wrappers.METAWORLD_TASKS
    assert len(wrappers.MW_IDS) == 50 and all(not task.endswith("-v3") for task in wrappers.METAWORLD_TASKS)


def test_scripted_policy_succeeds(drawer):
    policy = ENV_POLICY_MAP["drawer-open-v3"]()
    _, info = drawer.reset(seed=1)
    steps = 0
    while not info["success"] and steps < 250:
        _, _, _, _, info = drawer.step(policy.get_action(info["state"]))
        steps += 1
    assert info["success"] and steps < 150, steps  # about 45 agent steps (90 frames)


def test_seeding_makes_goals_and_frames_reproducible(drawer):
    def episode(seed):
        obs, info = drawer.reset(seed=seed)
        drawer.action_space.seed(seed)
        frames, states = [obs], [info["state"]]
        for _ in range(5):
            obs, _, _, _, info = drawer.step(drawer.action_space.sample())
            frames.append(obs)
            states.append(info["state"])
        return np.stack(frames), np.stack(states)

    frames_a, states_a = episode(7)
    frames_b, states_b = episode(7)
    np.testing.assert_array_equal(frames_a, frames_b)
    np.testing.assert_array_equal(states_a, states_b)
    _, states_c = episode(8)
    assert not np.allclose(states_a[0, -3:], states_c[0, -3:])  # another goal (the last 3 numbers)


def test_frames_are_upright_rotations_of_metaworlds_own():
    raw = gym.make(
        "Meta-World/MT1", env_name="drawer-open-v3", render_mode="rgb_array", camera_name="corner2",
        width=64, height=64, seed=0, disable_env_checker=True,
    )
    raw.reset(seed=0)
    model, data = raw.unwrapped.model, raw.unwrapped.data
    rolled = raw.render()  # Meta-world's own frame
    raw.close()
    with mujoco.Renderer(model, 64, 64) as renderer:
        table_row, gripper_row = mean_rows(renderer, data, "corner2")
        assert table_row < gripper_row  # upside down: the table above the gripper
        assert make_cameras_upright(model, data) == ["corner", "corner2", "corner3", "corner4"]
        renderer.update_scene(data, camera="corner2")
        upright = renderer.render()
        difference = np.abs(upright.astype(int) - np.rot90(rolled, 2)).mean()
        assert difference < 1.0, difference  # a 180-degree rotation of the same picture...
        assert np.abs(upright.astype(int) - rolled[::-1]).mean() > 10 * max(difference, 1.0)  # ...not a flip
        for camera in ("corner", "corner2", "corner3", "corner4", "behindGripper"):
            table_row, gripper_row = mean_rows(renderer, data, camera)
            assert table_row > gripper_row, camera  # the table is below the gripper, which is above it


def test_env_frames_are_upright_for_every_camera():
    env = wrappers.MetaWorldPixelEnv("drawer-open", camera="corner", fast_render=False)
    obs, _ = env.reset(seed=0)
    with mujoco.Renderer(env.model, 64, 64) as renderer:  # the env shows what the model's camera sees
        renderer.update_scene(env.data, camera="corner")
        np.testing.assert_array_equal(obs, renderer.render())
        for camera in ("corner", "corner2", "corner3", "corner4", "behindGripper"):
            table_row, gripper_row = mean_rows(renderer, env.data, camera)
            assert table_row > gripper_row, camera
    env.close()


def test_frame_limit_truncates_and_meta_worlds_own_limit_does_not_interfere():
    env = wrappers.MetaWorldPixelEnv("reach", size=16, time_limit=601)
    env.reset(seed=0)
    for step in range(1, 302):
        _, _, terminated, truncated, info = env.step(np.zeros(4))
        assert not terminated and truncated == (step == 301)
    assert info["frames"] == 601
    env.close()


def test_make_passes_arguments_and_render_mode():
    env = wrappers.make("MW-reach", size=84, camera="topview", action_repeat=4, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (84, 84, 3) and env.render().shape == (256, 256, 3)
    assert env.step(np.zeros(4))[4]["frames"] == 4
    env.close()


def test_unknown_task_and_camera_name_the_nearest():
    with pytest.raises(wrappers.UnknownEnvError, match="MW-drawer-open"):
        wrappers.make("MW-drawer-opne")
    with pytest.raises(ValueError, match="drawer-open"):
        wrappers.MetaWorldPixelEnv("drawer-open-v3")
    with pytest.raises(ValueError, match="corner2"):
        wrappers.MetaWorldPixelEnv("reach", camera="corner_2")


class ScriptedAgent:
    """Meta-world's scripted policy behind SB3's ``predict``, reading the state the env put in ``info``."""

    def __init__(self, venv, task: str) -> None:
        self.venv, self.policy = venv, ENV_POLICY_MAP[f"{task}-v3"]()

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        sim_state = self.venv.envs[0].unwrapped._state()
        return np.clip(self.policy.get_action(sim_state), -1, 1)[None], state


def test_sb3_reads_the_success_rate_from_is_success():
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: Monitor(wrappers.make("MW-drawer-open", size=16, time_limit=150))])
    venv.seed(1)
    callback = EvalCallback(venv, n_eval_episodes=2)  # SB3's own reader of info["is_success"]
    read_success = callback._log_success_callback
    evaluate_policy(ScriptedAgent(venv, "drawer-open"), venv, n_eval_episodes=2, callback=read_success)
    assert callback._is_success_buffer == [True, True]  # the drawer opens at ~90 of the 150 frames

    callback._is_success_buffer.clear()
    idle = type("Idle", (), {"predict": lambda self, obs, state=None, **_: (np.zeros((1, 4)), state)})()
    evaluate_policy(idle, venv, n_eval_episodes=1, callback=read_success)
    assert callback._is_success_buffer == [False]
    venv.close()


def test_is_success_holds_once_any_step_of_the_episode_succeeded(drawer):
    policy = ENV_POLICY_MAP["drawer-open-v3"]()
    _, info = drawer.reset(seed=1)
    assert info["is_success"] is False
    while not info["success"]:
        _, _, _, _, info = drawer.step(policy.get_action(info["state"]))
        assert info["is_success"] == info["success"]
    for _ in range(3):  # pushing back the other way: the episode has succeeded all the same
        _, _, _, _, info = drawer.step(-np.ones(4))
        assert info["is_success"] is True
    _, info = drawer.reset(seed=2)
    assert info["is_success"] is False and drawer.step(np.zeros(4))[4]["is_success"] is False
