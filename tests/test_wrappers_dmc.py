"""The DMC pixel env: spaces, seeding, action repeat, frame limit, registration, errors."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from dm_control import suite
from gymnasium.utils.env_checker import check_env

import wrappers


@pytest.fixture(scope="module")
def cheetah():
    env = wrappers.DMCPixelEnv("cheetah", "run")
    yield env
    env.close()


def rollout(env, seed, steps):
    """Frames, rewards and infos of ``steps`` steps with actions drawn from a seeded action space."""
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    frames, rewards, infos = [obs], [], [info]
    for _ in range(steps):
        obs, reward, _, _, info = env.step(env.action_space.sample())
        frames.append(obs)
        rewards.append(reward)
        infos.append(info)
    return np.stack(frames), np.array(rewards), infos


def test_check_env_passes_without_observation_warnings():
    env = gym.make("DMC-cartpole-balance")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert not [w for w in caught if "observation" in str(w.message).lower()], [str(w.message) for w in caught]


def test_spaces_and_info(cheetah):
    assert cheetah.observation_space == gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    assert cheetah.action_space == gym.spaces.Box(-1, 1, (6,), np.float32)
    obs, info = cheetah.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and obs.std() > 10
    assert info["frames"] == 0 and info["state"].dtype == np.float64 and info["state"].shape == (17,)
    obs, reward, terminated, truncated, info = cheetah.step(np.zeros(6))
    assert info["frames"] == 2 and isinstance(reward, float) and not terminated and not truncated
    assert cheetah.metadata["render_fps"] == 50  # 100 frames/s, 2 frames per step


def test_same_seed_same_frames_and_rewards(cheetah):
    frames_a, rewards_a, infos_a = rollout(cheetah, seed=3, steps=20)
    frames_b, rewards_b, infos_b = rollout(cheetah, seed=3, steps=20)
    np.testing.assert_array_equal(frames_a, frames_b)
    np.testing.assert_array_equal(rewards_a, rewards_b)
    np.testing.assert_array_equal(infos_a[-1]["state"], infos_b[-1]["state"])
    frames_c, _, _ = rollout(cheetah, seed=4, steps=0)
    assert not np.array_equal(frames_a[0], frames_c[0])  # cheetah's joints start at random angles


def test_action_repeat_sums_rewards():
    repeat1, repeat2 = wrappers.DMCPixelEnv("walker", "walk", action_repeat=1), wrappers.DMCPixelEnv("walker", "walk")
    obs1, _ = repeat1.reset(seed=5)
    obs2, _ = repeat2.reset(seed=5)
    np.testing.assert_array_equal(obs1, obs2)
    rng = np.random.default_rng(0)
    for _ in range(10):
        action = rng.uniform(-1, 1, 6)
        obs2, reward2, *_, info2 = repeat2.step(action)
        _, reward_a, *_ = repeat1.step(action)
        obs1, reward_b, *_, info1 = repeat1.step(action)
        assert reward2 == pytest.approx(reward_a + reward_b)
        np.testing.assert_array_equal(obs1, obs2)
        np.testing.assert_array_equal(info1["state"], info2["state"])
        assert info1["frames"] == info2["frames"]
    assert reward2 > 0
    repeat1.close()
    repeat2.close()


@pytest.mark.parametrize("domain, task", [("cheetah", "run"), ("walker", "walk"), ("finger", "spin")])
def test_frames_rewards_and_state_equal_dm_controls_own_step(domain, task):
    env = wrappers.DMCPixelEnv(domain, task, size=16)
    env.reset(seed=3)
    library = suite.load(domain, task, task_kwargs={"time_limit": float("inf")},
                         environment_kwargs={"flat_observation": True})
    library.reset()
    library.physics.set_state(env.physics.get_state())
    library.physics.forward()
    rng = np.random.default_rng(1)
    spec = library.action_spec()
    for _ in range(20):
        action = rng.uniform(-1, 1, spec.shape)
        _, reward, *_, info = env.step(action)
        scaled = spec.minimum + (action + 1) / 2 * (spec.maximum - spec.minimum)
        steps = [library.step(scaled) for _ in range(env.action_repeat)]
        assert reward == pytest.approx(sum(step.reward for step in steps), abs=1e-12)
        np.testing.assert_array_equal(info["state"], steps[-1].observation["observations"])
    np.testing.assert_array_equal(env.physics.data.qpos, library.physics.data.qpos)
    env.close()


def test_an_unstable_simulation_raises_dm_controls_physics_error():
    from dm_control.rl.control import PhysicsError

    env = wrappers.DMCPixelEnv("cartpole", "balance", size=8)
    env.reset(seed=0)
    env.physics.data.qvel[:] = np.nan
    with pytest.raises(PhysicsError, match="Physics state is invalid"):
        env.step(np.zeros(1))
    env.close()


def test_truncation_at_the_frame_limit():
    env = wrappers.DMCPixelEnv("cartpole", "balance", size=16, time_limit=9)
    env.reset(seed=0)
    flags = [env.step(np.zeros(1))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]
    assert env.step(np.zeros(1))[4]["frames"] == 10 and env.reset()[1]["frames"] == 0
    env.close()


def test_default_episode_is_500_steps_of_1000_frames():
    env = gym.make("DMC-cartpole-balance", size=8)
    env.reset(seed=0)
    for step in range(1, 501):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated and truncated == (step == 500)
    assert info["frames"] == 1000
    env.close()


def test_make_passes_arguments():
    env = gym.make("DMC-reacher-easy", size=84, camera=1, action_repeat=4)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (84, 84, 3) and env.observation_space.shape == (84, 84, 3)
    assert env.step(env.action_space.sample())[4]["frames"] == 4
    default = wrappers.make("DMC-reacher-easy", size=84)
    assert not np.array_equal(obs, default.reset(seed=0)[0])  # camera 1, not 0
    env.close()
    default.close()


def test_render_mode_gives_a_larger_frame():
    env = wrappers.make("DMC-cheetah-run", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert obs.shape == (64, 64, 3) and frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    env.close()


def test_quadruped_uses_camera_2_and_runs():
    env = wrappers.make("DMC-quadruped-walk")
    env.reset(seed=0)
    assert env.unwrapped.camera == 2 and env.step(env.action_space.sample())[4]["state"].shape == (78,)
    env.close()


def test_registration_covers_all_tasks():
    assert len(wrappers.DMC_IDS) == len(suite.ALL_TASKS)
    for env_id in ("DMC-cheetah-run", "DMC-ball_in_cup-catch", "DMC-humanoid_CMU-run"):
        assert env_id in gym.registry and gym.spec(env_id).max_episode_steps is None


def test_unknown_id_and_task_name_the_nearest():
    with pytest.raises(wrappers.UnknownEnvError, match="DMC-cheetah-run") as error:
        wrappers.make("DMC-cheeta-run")
    assert isinstance(error.value, ValueError) and isinstance(error.value, gym.error.Error)
    with pytest.raises(ValueError, match="cheetah-run"):
        wrappers.DMCPixelEnv("cheetah", "rnu")
    with pytest.raises(gym.error.Error, match="ball_in_cup-catch"):
        wrappers.DMCPixelEnv("ball-in-cup", "catch")


def test_one_render_per_agent_step(monkeypatch):
    """Action repeat steps the physics `action_repeat` times but renders the agent's frame once."""
    from wrappers.rendering import FrameRenderer

    calls = []
    original = FrameRenderer.render
    monkeypatch.setattr(FrameRenderer, "render", lambda self, data: calls.append(1) or original(self, data))
    env = wrappers.make("DMC-cheetah-run", action_repeat=4)
    env.reset(seed=0)
    calls.clear()
    for _ in range(5):
        *_, info = env.step(env.action_space.sample())
    assert len(calls) == 5 and info["frames"] == 20
    env.close()
