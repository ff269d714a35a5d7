"""The VMBRL3 agent end to end on a tiny pixel env (tests/envs.py), tiny preset."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from envs import DotEnv
from gymnasium import spaces
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.nets.common import native_bf16, param_count

FAST = dict(size="tiny", learning_starts=100, batch_size=4, batch_length=16, pretrain_gradient_steps=2,
            buffer_size=5_000, mae_batch_size=32, encoder_warmup_steps=0, encoder_lr_warmup=0)


def _evaluate(model, episodes=4, deterministic=True):
    mean, _ = evaluate_policy(model, Monitor(DotEnv()), n_eval_episodes=episodes, deterministic=deterministic)
    return mean


def test_learns_to_beat_a_random_policy():
    env = DotEnv()
    random_returns = []
    for seed in range(6):  # seeded: an unseeded baseline made the test flaky (one random episode earned 41.6)
        env.reset(seed=seed)
        env.action_space.seed(seed)
        total, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            total += r
            done = term or trunc
        random_returns.append(total)
    settings = {**FAST, "learning_starts": 200, "batch_size": 8}
    # the same agent untrained (same seed, same initial weights): its deterministic actor already pushes right
    untrained = _evaluate(VMBRL3(DotEnv(), seed=0, **settings))
    model = VMBRL3(DotEnv(), seed=0, **settings)
    model.learn(700)
    learned = _evaluate(model)
    # Best return is ~48.6 (push right, stay at x=1); a random policy's episodes spread widely (-25 to 40, mean ~5).
    assert learned > untrained + 5 and learned > np.mean(random_returns) + 20, (learned, untrained, random_returns)
    assert learned > 45, learned  # near the best


def test_same_seed_same_losses_and_actions():
    def run():
        model = VMBRL3(DotEnv(), seed=3, **FAST)
        model.learn(140)
        return model.logger.name_to_value.copy(), model

    logs_a, a = run()
    logs_b, b = run()
    assert a._n_updates == b._n_updates > 0
    obs = np.random.default_rng(0).integers(0, 255, (2, 3, 64, 64), dtype=np.uint8)
    torch.manual_seed(0)
    act_a, _ = a.predict(obs, deterministic=True)
    torch.manual_seed(0)
    act_b, _ = b.predict(obs, deterministic=True)
    np.testing.assert_array_equal(act_a, act_b)
    losses = [k for k in logs_a if k.startswith("train/") and k.endswith("loss")]
    assert len(losses) >= 5 and all(logs_a[k] == logs_b[k] for k in losses), (logs_a, logs_b)
    state_a, state_b = a.policy.state_dict(), b.policy.state_dict()
    for name, value in state_a.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, state_b[name]), name


def test_save_load_gives_identical_actions(tmp_path):
    model = VMBRL3(DotEnv(), seed=1, **FAST)
    model.learn(130)
    model.save(tmp_path / "agent")
    loaded = VMBRL3.load(tmp_path / "agent", env=DummyVecEnv([DotEnv]))
    assert loaded._n_updates == model._n_updates and loaded.num_timesteps == model.num_timesteps
    frames = np.random.default_rng(0).integers(0, 255, (5, 2, 3, 64, 64), dtype=np.uint8)
    states = [None, None]
    starts = np.array([True, True])
    for t, obs in enumerate(frames):
        torch.manual_seed(t)
        act_a, states[0] = model.predict(obs, states[0], starts, deterministic=False)
        torch.manual_seed(t)
        act_b, states[1] = loaded.predict(obs, states[1], starts, deterministic=False)
        np.testing.assert_array_equal(act_a, act_b)
        starts = np.array([False, t == 2])
    for key, value in model.policy.model_optimizer.state_dict()["state"].items():
        torch.testing.assert_close(loaded.policy.model_optimizer.state_dict()["state"][key]["exp_avg"],
                                   value["exp_avg"])
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps + 20


def test_learn_without_a_log_dir_leaves_no_temp_folder(tmp_path, monkeypatch):
    """SB3 makes an empty SB3-<date> folder in the temp dir on every learn() without a log dir; VMBRL3 does not."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model = VMBRL3(DotEnv(), seed=1, verbose=1, **FAST)
    model.learn(40)
    assert not list(tmp_path.glob("SB3-*"))
    assert [type(f).__name__ for f in model.logger.output_formats] == ["HumanOutputFormat"]  # verbose 1: stdout
    model.set_logger(configure(str(tmp_path / "mine"), ["csv"]))  # a logger of one's own is kept
    model.learn(20, reset_num_timesteps=False)
    assert (tmp_path / "mine" / "progress.csv").is_file() and not list(tmp_path.glob("SB3-*"))


def test_replay_buffer_save_load(tmp_path):
    model = VMBRL3(DotEnv(), seed=1, **FAST)
    model.learn(60)
    model.save_replay_buffer(tmp_path / "replay.npz")
    other = VMBRL3(DotEnv(), seed=1, **FAST)
    other.load_replay_buffer(tmp_path / "replay.npz")
    assert other.replay_buffer.num_frames == model.replay_buffer.num_frames == 62


def test_frozen_task_agnostic_model_is_bit_identical_after_learn(tiny_checkpoint):
    model = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, seed=0, **FAST)
    before = {k: v.clone() for k, v in model.policy.world_model.task_agnostic.state_dict().items()}
    encoder_before = {k: v.clone() for k, v in model.policy.encoder.state_dict().items()}
    model.learn(130)
    assert model._n_updates > 0
    for key, value in model.policy.world_model.task_agnostic.state_dict().items():
        assert torch.equal(value, before[key]), key
    # The MAE keeps fine-tuning on replay, and the task-conditional model learns.
    assert any(not torch.equal(v, encoder_before[k]) for k, v in model.policy.encoder.state_dict().items())
    unfrozen = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, freeze_pretrained=False, seed=0, **FAST)
    unfrozen.learn(130)
    changed = [not torch.equal(v, before[k])
               for k, v in unfrozen.policy.world_model.task_agnostic.state_dict().items()]
    assert any(changed)


def test_pretrained_weights_are_loaded(tiny_checkpoint):
    from vmbrl3_sb3.common.checkpoint import load_pretrained

    ckpt = load_pretrained(tiny_checkpoint)
    model = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, **FAST)
    for key, value in ckpt.task_agnostic.items():
        assert torch.equal(model.policy.world_model.task_agnostic.state_dict()[key], value)
    naive = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, variant="naive_finetune", **FAST)
    assert torch.equal(naive.policy.world_model.task_conditional.rssm.gru.weight_hh,
                       ckpt.task_agnostic["rssm.gru.weight_hh"])
    with pytest.raises(ValueError, match="size: checkpoint 'tiny' vs agent 'small'"):
        VMBRL3(DotEnv(), pretrained=tiny_checkpoint, size="small")
    with pytest.raises(ValueError, match="scratch"):
        VMBRL3(DotEnv(), pretrained=tiny_checkpoint, variant="scratch", size="tiny")


@pytest.mark.parametrize("variant,encoder", [("scratch", "conv_mae"), ("naive_finetune", "mae"),
                                             ("vmbrl3", "cnn")])
def test_variants_and_encoders_train(variant, encoder):
    model = VMBRL3(DotEnv(), variant=variant, encoder=encoder, seed=0, **FAST)
    model.learn(110)
    assert model._n_updates >= 2
    assert np.isfinite(model.logger.name_to_value["train/model_loss"])


def test_evaluate_policy_and_callbacks_with_several_envs(tmp_path):
    env = DummyVecEnv([DotEnv, DotEnv])
    model = VMBRL3(env, seed=0, **FAST)
    eval_cb = EvalCallback(Monitor(DotEnv()), n_eval_episodes=1, eval_freq=60, log_path=str(tmp_path / "eval"))
    ckpt_cb = CheckpointCallback(save_freq=60, save_path=str(tmp_path / "ckpt"))
    model.learn(240, callback=[eval_cb, ckpt_cb])
    assert (tmp_path / "eval" / "evaluations.npz").is_file()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    mean, std = evaluate_policy(model, DummyVecEnv([DotEnv, DotEnv]), n_eval_episodes=2)
    assert np.isfinite(mean)
    assert "time/env_frames" in model.logger.name_to_value or model.num_timesteps == 240


def test_predict_for_several_envs_keeps_each_env_its_own_state():
    """What vmbrl3 train's parallel evaluation envs rely on: in one batch, each env's action and next state are
    what that env alone would get."""
    model = VMBRL3(DotEnv(), seed=0, **FAST)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    fresh = model.policy.initial_state(1)
    carried = tuple(rng.normal(size=part.shape).astype(np.float32) for part in fresh)  # mid-episode, unlike fresh
    state = tuple(np.concatenate([a, b]) for a, b in zip(fresh, carried, strict=True))
    actions, after = model.predict(frames, state, np.zeros(2, dtype=bool), deterministic=True)
    for i, alone in enumerate((fresh, carried)):
        action, next_state = model.predict(frames[i : i + 1], alone, np.zeros(1, dtype=bool), deterministic=True)
        np.testing.assert_allclose(actions[i], action[0], atol=1e-5)
        for together, single in zip(after, next_state, strict=True):
            np.testing.assert_allclose(together[i], single[0], atol=1e-5)
    assert np.abs(actions[0] - actions[1]).max() > 1e-3  # the carried state changed env 1's action


def test_bad_envs_get_clear_errors():
    class DiscreteDot(DotEnv):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Discrete(3)

    class StateEnv(gym.Env):
        observation_space = spaces.Box(-1, 1, (4,), np.float32)
        action_space = spaces.Box(-1, 1, (1,), np.float32)

    with pytest.raises(ValueError, match="continuous"):
        VMBRL3(DiscreteDot(), size="tiny")
    with pytest.raises(ValueError, match="image observations"):
        VMBRL3(StateEnv(), size="tiny")
    with pytest.raises(ValueError, match="divisible by 8"):
        VMBRL3(DotEnv(size=60), size="tiny")
    with pytest.raises(ValueError, match="total_timesteps"):
        VMBRL3(DotEnv(), **FAST).learn(0)
    with pytest.raises(ValueError, match="Unknown size preset"):
        VMBRL3(DotEnv(), size="huge")


def test_parameter_counts_of_the_presets():
    tiny = VMBRL3(DotEnv(), size="tiny", buffer_size=1000)  # a 1e6 buffer held 12 GiB in the test process
    assert param_count(tiny.policy) - param_count(tiny.policy.behavior.target_critic) < 1_000_000
    paper = VMBRL3(DotEnv(), size="paper", buffer_size=1000)
    total = param_count(paper.policy) - param_count(paper.policy.behavior.target_critic)
    assert 36e6 * 0.85 <= total <= 36e6 * 1.15, total


def test_bf16_autocast_trains_in_bfloat16_with_float32_losses():
    native = native_bf16(torch.device("cpu"))
    assert VMBRL3(DotEnv(), **FAST).autocast_dtype is (torch.bfloat16 if native else None)  # "auto"
    assert VMBRL3(DotEnv(), autocast="off", **FAST).autocast_dtype is None
    with pytest.raises(ValueError, match="autocast must be one of"):
        VMBRL3(DotEnv(), autocast="fp8", **FAST)
    model = VMBRL3(DotEnv(), seed=0, autocast="bf16", **FAST)
    model.learn(110)
    assert model.autocast_dtype is torch.bfloat16 and model._n_updates > 0
    before = {k: v.clone() for k, v in model.policy.state_dict().items() if isinstance(v, torch.Tensor)}
    seen = []
    hook = model.policy.world_model.task_conditional.representation.register_forward_hook(
        lambda module, args, out: seen.append(out.dtype))
    metrics = model._update(model.batch_size)
    hook.remove()
    assert seen == [torch.bfloat16]  # the matmuls ran in bfloat16 ...
    assert all(np.isfinite(v) for v in metrics.values()) and model.guard.total_skips == 0  # ... the losses did not
    assert all(p.dtype == torch.float32 for p in model.policy.parameters())
    assert any(not torch.equal(v, model.policy.state_dict()[k]) for k, v in before.items())
