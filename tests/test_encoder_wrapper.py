"""The pre-trained-encoder observation wrappers feed SB3's model-free agents."""

import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from envs import DotEnv
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from vmbrl3_sb3.common.checkpoint import load_pretrained
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.nets import make_encoder
from wrappers.encoder import MAEFeatures, VecMAEFeatures


def _reference_encoder(path):
    ckpt = load_pretrained(path)
    encoder = make_encoder("conv_mae", get_preset("tiny"))
    encoder.load_state_dict(ckpt.encoder)
    return encoder.eval()


def test_features_are_the_checkpoints_pooled_tokens(tiny_checkpoint):
    env = MAEFeatures(DotEnv(), tiny_checkpoint)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (32,) and obs.shape == (32,) and obs.dtype == np.float32
    frame = DotEnv().reset(seed=0)[0]
    with torch.no_grad():
        expected = _reference_encoder(tiny_checkpoint).features(
            torch.as_tensor(frame).permute(2, 0, 1)[None]).mean(1)[0].numpy()
    np.testing.assert_allclose(obs, expected, rtol=1e-5, atol=1e-5)
    tokens = MAEFeatures(DotEnv(), tiny_checkpoint, output="tokens")
    assert tokens.reset(seed=0)[0].shape == (16, 32)  # the tiny preset's 4x4 grid of 32-wide tokens


def test_sac_learns_steps_on_pretrained_features(tiny_checkpoint):
    venv = VecMAEFeatures(DummyVecEnv([DotEnv, DotEnv]), tiny_checkpoint)
    model = SAC("MlpPolicy", venv, learning_starts=100, batch_size=32, seed=0, buffer_size=2000)
    model.learn(300)
    assert model.num_timesteps == 300 and model.replay_buffer.observations.shape[-1] == 32
    assert np.isfinite(model.replay_buffer.observations[: model.replay_buffer.pos]).all()


def test_wrong_frames_are_a_clear_error(tiny_checkpoint):
    with pytest.raises(ValueError, match="make the env with size=64"):
        MAEFeatures(DotEnv(size=32), tiny_checkpoint)
    with pytest.raises(ValueError, match="output must be one of"):
        MAEFeatures(DotEnv(), tiny_checkpoint, output="cls")
    assert isinstance(gym.make("DMC-cheetah-run").observation_space, gym.spaces.Box)


README = Path(__file__).resolve().parent.parent / "README.md"


@pytest.mark.slow  # a subprocess
def test_wrappers_exports_the_encoder_wrappers_lazily():
    code = ("import sys, wrappers\n"
            "heavy = [m for m in ('torch', 'vmbrl3_sb3', 'stable_baselines3') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "from wrappers import MAEFeatures, VecMAEFeatures\n"
            "import wrappers.encoder as e\n"
            "assert MAEFeatures is e.MAEFeatures and VecMAEFeatures is e.VecMAEFeatures and 'torch' in sys.modules")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    with pytest.raises(AttributeError, match="no attribute 'NoSuchWrapper'"):
        import wrappers

        wrappers.NoSuchWrapper  # noqa: B018


def test_readme_sac_example_runs(tmp_path, monkeypatch):
    """The README's SAC-on-MAE-features example, as written, with 300 steps instead of 100,000."""
    text = README.read_text()
    block = re.search(r"<!-- example: encoder-sac\b.*?-->\n```python\n(.*?)```", text, re.S).group(1)
    assert "total_timesteps=100_000" in block
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(block.replace("total_timesteps=100_000", "total_timesteps=300"), "README.md", "exec"), namespace)
    model, env = namespace["model"], namespace["env"]
    assert env.observation_space.shape == (64,) and model.num_timesteps == 300 and model._n_updates > 0
    assert np.isfinite(model.replay_buffer.observations[:300]).all() and (tmp_path / "sac_cheetah_mae.zip").is_file()
    env.close()
