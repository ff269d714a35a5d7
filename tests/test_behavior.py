"""Behavior learning: lambda-returns, action distributions, and the actor-critic on a toy model."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from vmbrl3_sb3.agent.behavior import ActorCritic, lambda_return
from vmbrl3_sb3.nets.distributions import TanhNormal, TruncNormal, make_action_dist

# ---------------------------------------------------------------- lambda_return

# Two columns, H = 3: rewards r_t, values v_t (v_0 is never used), discounts d_t, bootstrap v_3.
REWARD = torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
VALUE = torch.tensor([[0.5, 0.5], [1.0, 1.0], [2.0, 2.0]])
DISCOUNT = torch.tensor([[0.9, 0.9], [0.9, 0.9], [0.9, 0.0]])
BOOTSTRAP = torch.tensor([4.0, 4.0])


def test_lambda_return_by_hand():
    # lambda = 0.5, R_t = r_t + d_t * (0.5 * v_{t+1} + 0.5 * R_{t+1}), R_3 = v_3 = 4.
    # column 0: R_2 = 3 + 0.9 * 4 = 6.6
    #           R_1 = 2 + 0.9 * (0.5 * 2 + 0.5 * 6.6) = 2 + 0.9 * 4.3 = 5.87
    #           R_0 = 1 + 0.9 * (0.5 * 1 + 0.5 * 5.87) = 1 + 0.9 * 3.435 = 4.0915
    # column 1 (d_2 = 0, terminal): R_2 = 3
    #           R_1 = 2 + 0.9 * (0.5 * 2 + 0.5 * 3) = 4.25
    #           R_0 = 1 + 0.9 * (0.5 * 1 + 0.5 * 4.25) = 3.3625
    expected = torch.tensor([[4.0915, 3.3625], [5.87, 4.25], [6.6, 3.0]])
    out = lambda_return(REWARD, VALUE, DISCOUNT, BOOTSTRAP, 0.5)
    assert out.shape == (3, 2)
    torch.testing.assert_close(out, expected)


def test_lambda_return_monte_carlo_and_td0():
    mc = lambda_return(REWARD, VALUE, DISCOUNT, BOOTSTRAP, 1.0)[:, 0]
    # lambda = 1: discounted rewards plus the discounted bootstrap; the values are ignored.
    expected_mc = torch.tensor([1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 4, 2 + 0.9 * 3 + 0.81 * 4, 3 + 0.9 * 4])
    torch.testing.assert_close(mc, expected_mc)
    td0 = lambda_return(REWARD, VALUE, DISCOUNT, BOOTSTRAP, 0.0)[:, 0]
    # lambda = 0: R_t = r_t + d_t * v_{t+1}.
    torch.testing.assert_close(td0, torch.tensor([1 + 0.9 * 1.0, 2 + 0.9 * 2.0, 3 + 0.9 * 4.0]))


# ---------------------------------------------------------------- distributions

# Raw network outputs (mean part, std part), including saturating extremes; A = 2.
RAW = torch.tensor(
    [
        [0.0, 0.0, 0.0, 0.0],
        [50.0, -50.0, -50.0, -50.0],
        [-50.0, 50.0, 50.0, 50.0],
        [3.0, -0.5, 10.0, -10.0],
    ]
)


@pytest.mark.parametrize("name", ["trunc_normal", "tanh_normal"])
def test_distribution_bounds_gradients_and_finiteness(name):
    torch.manual_seed(0)
    raw = RAW.clone().requires_grad_(True)
    dist = make_action_dist(name, raw)
    sample = dist.rsample((500,))
    assert sample.shape == (500, 4, 2)
    assert sample.abs().max() <= 1.0
    assert dist.sample().abs().max() <= 1.0
    entropy = dist.entropy()
    assert entropy.shape == (4,) and torch.isfinite(entropy).all()
    bounds = torch.tensor([[1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0]])
    logp = dist.log_prob(bounds)
    assert logp.shape == (4,) and torch.isfinite(logp).all()
    (sample.sum() + entropy.sum() + logp.sum()).backward()
    assert raw.grad is not None and torch.isfinite(raw.grad).all()
    assert raw.grad[0].abs().sum() > 0


def test_trunc_normal_mode_and_closed_forms():
    raw = torch.randn(5, 6)
    dist = make_action_dist("trunc_normal", raw)
    torch.testing.assert_close(dist.mode(), torch.tanh(raw[:, :3]))
    # Narrow and centred: the truncation is negligible, so the formulas are the normal's.
    narrow = TruncNormal(torch.zeros(1), torch.full((1,), 0.1))
    torch.testing.assert_close(narrow.entropy(), torch.tensor(0.5 * math.log(2 * math.pi * math.e * 0.01)))
    normal_logp = -0.5 * 4.0 - 0.5 * math.log(2 * math.pi) - math.log(0.1)
    torch.testing.assert_close(narrow.log_prob(torch.tensor([0.2])), torch.tensor(normal_logp))
    assert narrow.log_prob(torch.tensor([1.5])) == -math.inf


def test_trunc_normal_samples_follow_the_truncated_density():
    torch.manual_seed(0)
    dist = TruncNormal(torch.tensor([0.8]), torch.tensor([0.5]))
    sample = dist.sample((20000,))
    # Histogram of the samples vs the density on 8 bins of [-1, 1].
    edges = torch.linspace(-1, 1, 9)
    mids = (edges[1:] + edges[:-1]) / 2
    counts = torch.histc(sample, bins=8, min=-1, max=1) / sample.numel()
    density = dist.log_prob(mids[:, None]).exp() * 0.25
    torch.testing.assert_close(counts, density, atol=0.02, rtol=0.1)


def test_tanh_normal_mode():
    raw = torch.randn(5, 6)
    dist = make_action_dist("tanh_normal", raw)
    assert isinstance(dist, TanhNormal)
    torch.testing.assert_close(dist.mode(), torch.tanh(5 * torch.tanh(raw[:, :3] / 5)))


def test_unknown_distribution():
    with pytest.raises(ValueError, match="trunc_normal"):
        make_action_dist("beta", torch.zeros(1, 2))


# ---------------------------------------------------------------- actor-critic on a toy world


class ToyWorld(nn.Module):
    """1-D point: feat = x (N, 1), x' = x + gain * action, reward -(x - 1)^2."""

    def __init__(self):
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(0.1))

    def imagine(self, policy_fn, start: Tensor, horizon: int) -> Tensor:
        feats = [start]
        for _ in range(horizon):
            feats.append(feats[-1] + self.gain * policy_fn(feats[-1]))
        return torch.stack(feats, 0)

    def reward(self, feats: Tensor) -> Tensor:
        return -(feats[..., 0] - 1.0).square()


def make_agent(**kwargs) -> ActorCritic:
    config = dict(actor_dist="trunc_normal", actor_lr=1e-3, critic_lr=1e-3, eps=1e-5, grad_clip=100.0, gamma=0.99,
                  lambda_=0.95, entropy_coef=1e-4, target_update_interval=20, horizon=15)
    config.update(kwargs)
    return ActorCritic(1, 1, 32, 2, **config)


def toy_step(agent: ActorCritic, world: ToyWorld, n: int = 64, cont_fn=None) -> dict[str, float]:
    start = torch.rand(n, 1) * 2 - 1
    return agent.train_step(start, world.imagine, world.reward, cont_fn)


def policy_return(agent: ActorCritic, world: ToyWorld) -> float:
    """Discounted return of the deterministic policy from fixed starts in [-1, 1]."""
    with torch.no_grad():
        start = torch.linspace(-1, 1, 21)[:, None]
        feats = world.imagine(lambda f: agent.act(f, deterministic=True), start, agent.horizon)
        discounts = agent.gamma ** torch.arange(1, agent.horizon + 1, dtype=torch.float32)
        return (discounts[:, None] * world.reward(feats[1:])).sum(0).mean().item()


def test_actor_critic_learns_toy_task_without_touching_the_model():
    torch.manual_seed(0)
    world = ToyWorld()
    gain_before = world.gain.detach().clone()
    agent = make_agent()
    untrained = policy_return(agent, world)
    for _ in range(250):
        metrics = toy_step(agent, world)
    assert all(math.isfinite(v) for v in metrics.values())
    trained = policy_return(agent, world)
    action = agent.act(torch.zeros(1, 1), deterministic=True)
    assert action.shape == (1, 1) and action.item() > 0.5, action
    assert trained > untrained + 1.0, (untrained, trained)
    assert torch.equal(world.gain, gain_before) and world.gain.grad is None
    assert all(p.grad is None for p in agent.target_critic.parameters())
    assert agent.updates == 250


def test_target_critic_hard_update_interval():
    torch.manual_seed(0)
    world = ToyWorld()
    agent = make_agent(target_update_interval=3)
    assert all(not p.requires_grad for p in agent.target_critic.parameters())

    def same() -> bool:
        return all(
            torch.equal(a, b) for a, b in zip(agent.critic.parameters(), agent.target_critic.parameters(), strict=True)
        )

    assert same()
    initial = [p.clone() for p in agent.target_critic.parameters()]
    for count, expect in [(1, False), (2, False), (3, True), (4, False), (5, False), (6, True)]:
        toy_step(agent, world, n=8)
        assert agent.updates == count and same() == expect, count
        if count < 3:
            assert all(torch.equal(a, b) for a, b in zip(initial, agent.target_critic.parameters(), strict=True))


def test_same_seed_gives_same_metrics():
    def run() -> list[dict[str, float]]:
        torch.manual_seed(123)
        world, agent = ToyWorld(), make_agent()
        return [toy_step(agent, world, n=16) for _ in range(3)]

    first, second = run(), run()
    assert first == second
    assert set(first[0]) == {
        "actor_loss",
        "critic_loss",
        "actor_entropy",
        "imagined_reward_mean",
        "value_mean",
        "target_mean",
        "actor_grad_norm",
        "critic_grad_norm",
    }


def test_continuation_tanh_normal_and_state_dict():
    torch.manual_seed(0)
    world = ToyWorld()
    agent = make_agent(actor_dist="tanh_normal", horizon=5)

    def cont_fn(feats: Tensor) -> Tensor:
        # Terminal once x passes 0.5: later steps get weight 0.
        return (feats[..., 0] < 0.5).float()

    for _ in range(3):
        metrics = toy_step(agent, world, n=16, cont_fn=cont_fn)
    assert all(math.isfinite(v) for v in metrics.values())
    copy = make_agent(actor_dist="tanh_normal", horizon=5)
    copy.load_state_dict(agent.state_dict())
    assert copy.updates == 3
    feat = torch.randn(4, 1)
    torch.testing.assert_close(copy.act(feat, deterministic=True), agent.act(feat, deterministic=True))
    with pytest.raises(ValueError, match="actor_dist"):
        make_agent(actor_dist="gaussian")
