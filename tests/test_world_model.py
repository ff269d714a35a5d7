"""RSSM, KL balancing and the stage-2/3 world models on tiny settings."""

import math

import pytest
import torch

from vmbrl3_sb3.agent.world_model import TaskAgnosticModel, WorldModel
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.nets.rssm import RSSM, State, categorical_kl, kl_balance_loss

TINY = get_preset("tiny")
L, D, A = 64, TINY.mae_width, 2
#: The stacked model as VMBRL3 builds it by default.
STACKED = dict(variant="vmbrl3", concat_embed=True, use_continuation=False, intrinsic_bonus=False)


def _structured_batch(batch=4, steps=8, seed=0):
    """Tokens of a smooth, predictable sequence and matching actions/rewards."""
    g = torch.Generator().manual_seed(seed)
    basis = torch.randn(4, L * D, generator=g)
    coeff = torch.randn(batch, 1, 4, generator=g) + 0.1 * torch.arange(steps).view(1, steps, 1)
    tokens = (coeff @ basis).view(batch, steps, L, D) / 2
    actions = torch.tanh(torch.randn(batch, steps, A, generator=g))
    actions[:, 0] = 0
    rewards = actions.sum(-1)
    return tokens, actions, rewards, torch.zeros(batch, steps, dtype=torch.bool)


def test_kl_balance_matches_hand_computation():
    post_param = torch.log(torch.tensor([[[0.9, 0.1]]])).requires_grad_(True)
    prior_param = torch.log(torch.tensor([[[0.5, 0.5]]])).requires_grad_(True)
    kl_value = 0.9 * math.log(0.9 / 0.5) + 0.1 * math.log(0.1 / 0.5)  # 0.36806
    assert categorical_kl(post_param, prior_param).item() == pytest.approx(kl_value, abs=1e-6)
    loss, kl = kl_balance_loss(post_param, prior_param, balance=0.8, free_nats=0.0)
    assert loss.item() == pytest.approx(kl_value, abs=1e-6)
    assert kl.item() == pytest.approx(kl_value, abs=1e-6)
    loss.backward()
    # Same KL gradients as the unbalanced KL, scaled 0.8 for the prior and 0.2 for the posterior.
    post_ref = post_param.detach().clone().requires_grad_(True)
    prior_ref = prior_param.detach().clone().requires_grad_(True)
    categorical_kl(post_ref, prior_ref).sum().backward()
    torch.testing.assert_close(prior_param.grad, 0.8 * prior_ref.grad)
    torch.testing.assert_close(post_param.grad, 0.2 * post_ref.grad)


def test_free_nats_clip_the_kl_and_its_gradient():
    post = torch.log(torch.tensor([[[0.9, 0.1]]])).requires_grad_(True)
    prior = torch.log(torch.tensor([[[0.5, 0.5]]])).requires_grad_(True)
    loss, _ = kl_balance_loss(post, prior, balance=0.8, free_nats=1.0)
    assert loss.item() == pytest.approx(1.0)
    loss.backward()
    assert torch.all(post.grad == 0) and torch.all(prior.grad == 0)


def test_rssm_shapes_unimix_and_straight_through():
    rssm = RSSM(TINY.deter, TINY.hidden, TINY.stoch, TINY.classes, A, post_in_dim=D)
    x = rssm.project_posterior_input(torch.randn(3, 5, D))
    actions = torch.randn(3, 5, A)
    states, post, prior = rssm.observe(x, actions)
    assert states.deter.shape == (3, 5, TINY.deter)
    assert states.stoch.shape == (3, 5, TINY.stoch, TINY.classes)
    assert post.shape == prior.shape == (3, 5, TINY.stoch, TINY.classes)
    assert states.feat().shape == (3, 5, rssm.feat_dim)
    probs = post.exp()
    torch.testing.assert_close(probs.sum(-1), torch.ones(3, 5, TINY.stoch))
    assert probs.min() >= 0.01 / TINY.classes - 1e-6  # 1% uniform mix
    hard = states.stoch.detach()
    torch.testing.assert_close(hard, hard.round(), atol=1e-6, rtol=0)
    torch.testing.assert_close(hard.sum(-1), torch.ones(3, 5, TINY.stoch))
    states.stoch.sum().backward()  # straight-through: the sample carries gradients to the posterior
    assert rssm.post_out[-1].weight.grad is not None
    action_free = RSSM(TINY.deter, TINY.hidden, TINY.stoch, TINY.classes, 0, post_in_dim=D)
    s, _, _ = action_free.observe(action_free.project_posterior_input(torch.randn(2, 4, D)), None)
    assert s.deter.shape == (2, 4, TINY.deter)


def test_samples_follow_the_categorical_and_the_mode_is_the_argmax():
    torch.manual_seed(0)
    logits = torch.log_softmax(3 * torch.randn(4, 3, 5), -1)
    n = 100_000
    index = RSSM.sample(logits.expand(n, 4, 3, 5)).argmax(-1)
    freq = torch.nn.functional.one_hot(index, 5).float().mean(0)
    assert (freq - logits.exp()).abs().max() < 0.01  # 5 sigma of a frequency over 1e5 draws is ~0.008
    assert torch.equal(RSSM.sample(logits, deterministic=True).argmax(-1), logits.argmax(-1))


def test_task_agnostic_loss_falls_and_reaches_every_parameter():
    torch.manual_seed(0)
    model = TaskAgnosticModel(L, D, TINY)
    tokens, *_ = _structured_batch()
    loss, metrics, states, embed = model.loss(tokens)
    loss.backward()
    assert [n for n, p in model.named_parameters() if p.grad is None] == []
    assert embed.shape == (4, 8, D) and set(metrics) >= {"tf_rep_loss", "tf_kl"}
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss, metrics, _, _ = model.loss(tokens)
        first = first or metrics["tf_rep_loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert metrics["tf_rep_loss"] < 0.5 * first
    assert model.open_loop(tokens, context=3).shape == (4, 5, L, D)


@pytest.mark.parametrize("variant", ["vmbrl3", "naive_finetune"])
def test_world_model_loss_falls_and_gradients(variant):
    torch.manual_seed(0)
    wm = WorldModel(L, D, A, TINY, variant=variant, concat_embed=True, use_continuation=True, intrinsic_bonus=False)
    tokens, actions, rewards, term = _structured_batch()
    term[:, -1] = True
    frozen = variant == "vmbrl3"
    if frozen:
        wm.task_agnostic.requires_grad_(False)
    loss, metrics, obs = wm.loss(tokens, actions, rewards, term, frozen=frozen)
    loss.backward()
    trainable = [(n, p) for n, p in wm.named_parameters() if p.requires_grad]
    assert [n for n, p in trainable if p.grad is None] == []
    if frozen:
        assert all(p.grad is None for p in wm.task_agnostic.parameters())
    opt = torch.optim.Adam([p for _, p in trainable], lr=3e-3)
    first = None

    def open_loop_errors() -> tuple[float, float]:
        pred_tokens, pred_rewards = wm.open_loop(tokens, actions, context=3)
        assert pred_tokens.shape == (4, 5, L, D) and pred_rewards.shape == (4, 5)
        return (pred_tokens - tokens[:, 3:]).pow(2).mean().item(), (pred_rewards - rewards[:, 3:]).pow(2).mean().item()

    before = open_loop_errors()
    for _ in range(100):
        loss, metrics, obs = wm.loss(tokens, actions, rewards, term, frozen=frozen)
        first = first or dict(metrics)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert metrics["rep_loss"] < 0.5 * first["rep_loss"]
    assert metrics["reward_loss"] < 0.75 * first["reward_loss"]
    assert metrics["cont_loss"] < first["cont_loss"]
    after = open_loop_errors()
    assert after[0] < 0.5 * before[0] and after[1] < before[1]  # the prior learned to predict without frames
    start = obs.states.flatten().detach()
    feats = wm.imagine(lambda f: torch.zeros(f.shape[0], A), start, horizon=5)
    assert feats.shape == (6, 4 * 8, wm.task_conditional.rssm.feat_dim)


def test_unfrozen_stack_trains_the_task_agnostic_model_too():
    torch.manual_seed(0)
    wm = WorldModel(L, D, A, TINY, **STACKED)
    tokens, actions, rewards, term = _structured_batch()
    loss, metrics, _ = wm.loss(tokens, actions, rewards, term, frozen=False, beta_pre=1.0)
    loss.backward()
    assert "tf_rep_loss" in metrics
    assert all(p.grad is not None for p in wm.task_agnostic.parameters())


def test_load_task_agnostic_stacks_or_initialises_the_naive_model():
    torch.manual_seed(0)
    pretrained = TaskAgnosticModel(L, D, TINY)
    stacked = WorldModel(L, D, A, TINY, **STACKED)
    stacked.load_task_agnostic(pretrained)
    for (name, a), b in zip(pretrained.state_dict().items(), stacked.task_agnostic.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    rep_src = pretrained.representation.state_dict()
    for key, value in stacked.task_conditional.representation.state_dict().items():
        assert torch.equal(value, rep_src[key])
    naive = WorldModel(L, D, A, TINY, **{**STACKED, "variant": "naive_finetune"})
    naive.load_task_agnostic(pretrained)
    w_src = pretrained.rssm.img_in[0].weight
    w_dst = naive.task_conditional.rssm.img_in[0].weight
    assert torch.equal(w_dst[:, : w_src.shape[1]], w_src) and torch.all(w_dst[:, w_src.shape[1]:] == 0)
    assert torch.equal(naive.task_conditional.rssm.gru.weight_hh, pretrained.rssm.gru.weight_hh)
    # With zero actions the naive model filters exactly like the task-agnostic one.
    tokens, actions, _, _ = _structured_batch()
    torch.manual_seed(1)
    tf_states, _, _, _ = pretrained.observe(tokens)
    torch.manual_seed(1)
    obs = naive.observe(tokens, torch.zeros_like(actions))
    torch.testing.assert_close(obs.states.deter, tf_states.deter)


def test_unknown_variant_is_a_clear_error():
    with pytest.raises(ValueError, match="naive_finetune"):
        WorldModel(L, D, A, TINY, **{**STACKED, "variant": "stacked"})


def test_state_helpers():
    s = State(torch.zeros(2, 3, 4), torch.zeros(2, 3, 5, 6))
    assert s.flatten().deter.shape == (6, 4) and s.feat().shape == (2, 3, 34)
