"""Stable-Baselines3's own PPO with CnnPolicy trains on a DMC pixel id."""

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import wrappers  # noqa: F401


def test_ppo_cnn_policy_runs_on_a_dmc_id():
    venv = make_vec_env("DMC-cartpole-balance", n_envs=1, seed=0)  # registered by import wrappers  # noqa: F401
    model = PPO("CnnPolicy", venv, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=256)
    assert model.num_timesteps == 256
    obs = model.get_env().reset()  # SB3 transposes channel-last images for the CNN
    action, _ = model.predict(obs, deterministic=True)
    assert obs.shape == (1, 3, 64, 64) and action.shape == (1, 1) and np.all(np.abs(action) <= 1)
    venv.close()
