"""The stage-3 choices of VMBRL3: what learns, the MAE schedule, eq. 6's beta_pre and APV's intrinsic bonus."""

import pytest
import torch
from envs import DotEnv

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.agent.intrinsic import IntrinsicBonus
from vmbrl3_sb3.agent.world_model import WorldModel
from vmbrl3_sb3.common.presets import get_preset

FAST = dict(size="tiny", learning_starts=100, batch_size=4, batch_length=16, pretrain_gradient_steps=2,
            buffer_size=5_000, mae_batch_size=32, encoder_warmup_steps=0, encoder_lr_warmup=0)


def _copy(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def _changed(module, before):
    return {k for k, v in module.state_dict().items() if not torch.equal(v, before[k])}


def test_train_embedding_trains_only_the_token_encoder_of_the_frozen_model(tiny_checkpoint):
    model = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, train_embedding=True, seed=0, **FAST)
    task_agnostic = model.policy.world_model.task_agnostic
    before = _copy(task_agnostic)
    model.learn(130)
    changed = _changed(task_agnostic, before)
    assert changed and all(k.startswith("token_encoder.") for k in changed), changed
    # the default keeps all of it, the embedding included, bit-identical
    frozen = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, seed=0, **FAST)
    frozen.learn(130)
    assert not _changed(frozen.policy.world_model.task_agnostic, before)


def test_encoder_held_fixed_and_warmed_up(tiny_checkpoint, capsys):
    fixed = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, finetune_encoder=False, seed=0, **FAST)
    before = _copy(fixed.policy.encoder)
    fixed.learn(130)
    assert fixed._n_updates > 0 and not _changed(fixed.policy.encoder, before)

    warm = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, finetune_encoder=False, seed=0, verbose=1,
                  **{**FAST, "encoder_warmup_steps": 6, "encoder_lr_warmup": 4})
    warm.learn(130)
    said = capsys.readouterr().out
    assert "encoder warm-up: 6 MAE-only updates on the prefill data" in said and "encoder warm-up: 6/6" in said
    assert warm._encoder_updates == 6  # the warm-up's MAE updates, none after
    assert _changed(warm.policy.encoder, before)
    assert warm.policy.encoder_optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)

    ramp = VMBRL3(DotEnv(), pretrained=tiny_checkpoint, seed=0, **{**FAST, "encoder_lr_warmup": 10})
    ramp.learn(101)  # the first training call: pretrain_gradient_steps=2 updates, one MAE step each
    assert ramp._encoder_updates == 2
    assert ramp.policy.encoder_optimizer.param_groups[0]["lr"] == pytest.approx(3e-4 * 2 / 10)


def test_beta_pre_weights_the_task_agnostic_loss_of_a_fine_tuned_model():
    torch.manual_seed(0)
    wm = WorldModel(64, 32, 2, get_preset("tiny"), variant="vmbrl3", concat_embed=True, use_continuation=False,
                    intrinsic_bonus=False)
    tokens, actions = torch.randn(2, 8, 64, 32), torch.randn(2, 8, 2)
    rewards, term = torch.randn(2, 8), torch.zeros(2, 8)
    loss0, metrics0, _ = wm.loss(tokens, actions, rewards, term, frozen=False)  # eq. 6 with beta_tf = 0
    assert "tf_rep_loss" not in metrics0
    loss0.backward()
    assert wm.task_agnostic.rssm.gru.weight_hh.grad is not None  # trained through the task-conditional loss
    assert wm.task_agnostic.representation.proj.weight.grad is None  # its own loss is off
    loss1, metrics1, _ = wm.loss(tokens, actions, rewards, term, frozen=False, beta_pre=1.0)
    assert "tf_rep_loss" in metrics1 and loss1.item() > loss0.item()


def test_intrinsic_bonus_rewards_novel_states():
    bonus = IntrinsicBonus(feat_dim=12, k=2, window=3, queue_size=64, dim=8)
    torch.manual_seed(0)
    familiar = torch.zeros(4, 10, 12)
    filled = []
    for _ in range(5):
        out = bonus(familiar + 0.01 * torch.randn_like(familiar))
        filled.append(int(bonus.filled))
    assert out.shape == (4, 8)
    assert filled == [32, 64, 64, 64, 64]  # 4 x 8 windows per batch, a queue of 64
    novel = torch.cat([familiar[:1] + 0.01 * torch.randn(1, 10, 12), 5 + torch.randn(1, 10, 12)])
    out = bonus(novel)
    assert out[1].mean() > 10 * out[0].mean()
    with pytest.raises(ValueError, match="too short"):
        bonus(torch.zeros(1, 2, 12))


def test_intrinsic_beta_raises_the_reward_target_and_saves_its_queue(tmp_path):
    model = VMBRL3(DotEnv(), intrinsic_beta=0.1, variant="scratch", seed=0, **FAST)
    model.learn(110)
    intrinsic = model.policy.world_model.intrinsic
    assert int(intrinsic.filled) > 0
    assert model.logger.name_to_value["train/intrinsic_bonus"] > 0
    model.save(tmp_path / "agent.zip")
    loaded = VMBRL3.load(tmp_path / "agent.zip")
    assert torch.equal(loaded.policy.world_model.intrinsic.queue, intrinsic.queue)
    assert loaded.intrinsic_beta == 0.1
    with pytest.raises(ValueError, match="naive_finetune"):
        VMBRL3(DotEnv(), intrinsic_beta=0.1, variant="naive_finetune", **FAST)
    with pytest.raises(ValueError, match="intrinsic_beta=-1"):
        VMBRL3(DotEnv(), intrinsic_beta=-1, variant="scratch", **FAST)
