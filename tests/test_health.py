"""NumericalGuard: a NaN or inf loss or gradient never reaches the weights; too many in a row stop the run.

The agent-level tests run once ``VMBRL3`` has a ``guard`` (:class:`NumericalGuard`) used by its
update step with the parts ``encoder``, ``world_model``, ``actor`` and ``critic`` (skipped before).
"""

from __future__ import annotations

import logging

import pytest
import torch
from envs import DotEnv
from stable_baselines3.common.logger import Logger

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.agent.health import NonFiniteError, NumericalGuard

FAST = dict(size="tiny", learning_starts=100, batch_size=4, batch_length=16, pretrain_gradient_steps=2,
            buffer_size=5_000, mae_batch_size=32, encoder_warmup_steps=0, encoder_lr_warmup=0)


def _net() -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    return net, torch.optim.Adam(net.parameters(), lr=1e-2)


def _loss(net: torch.nn.Module, scale: float = 1.0) -> torch.Tensor:
    return (net(torch.ones(4, 3)) * scale).square().mean()


def _snapshot(net: torch.nn.Module, optimizer: torch.optim.Optimizer):
    params = {k: v.clone() for k, v in net.state_dict().items()}
    state = {i: {k: v.clone() for k, v in s.items()} for i, s in enumerate(optimizer.state.values())}
    return params, state


def _assert_same(before, net, optimizer):
    params, state = before
    for key, value in net.state_dict().items():
        assert torch.equal(value, params[key]), key
    assert len(optimizer.state) == len(state)
    for i, s in enumerate(optimizer.state.values()):
        for key, value in s.items():
            assert torch.equal(value, state[i][key]), key


def test_good_step_updates_the_weights():
    net, opt = _net()
    guard = NumericalGuard()
    before = net.weight.clone()
    norm = guard.step("world_model", opt, _loss(net), net.parameters(), clip=100.0)
    guard.end_update()
    assert norm > 0 and not torch.equal(before, net.weight)
    assert guard.total_skips == 0 and guard.consecutive == 0 and guard.updates == 1


@pytest.mark.parametrize("bad", ["nan_loss", "inf_loss", "nan_grad", "loss_only"])
def test_non_finite_step_is_skipped_bit_identical(bad, caplog):
    net, opt = _net()
    guard = NumericalGuard()
    guard.step("world_model", opt, _loss(net), net.parameters(), clip=100.0)
    before = _snapshot(net, opt)
    if bad == "nan_loss":
        loss = _loss(net, float("nan"))
    elif bad == "inf_loss":
        loss = _loss(net, 1e30)
    elif bad == "nan_grad":
        handle = net.bias.register_hook(lambda g: torch.full_like(g, float("nan")))
        loss = _loss(net)
    else:
        loss = _loss(net) + torch.tensor(float("nan"))
    with caplog.at_level(logging.WARNING, logger="vmbrl3_sb3.agent.health"):
        norm = guard.step("world_model", opt, loss, net.parameters(), clip=100.0)
    if bad == "nan_grad":
        handle.remove()
    _assert_same(before, net, opt)
    assert all(p.grad is None for p in net.parameters())
    assert guard.skips == {"world_model": 1} and guard.total_skips == 1
    assert "world_model" in caplog.text and "skipped" in caplog.text
    if bad == "nan_grad":
        assert not torch.isfinite(torch.tensor(norm))


def test_checks_and_manual_bookkeeping():
    net, _ = _net()
    guard = NumericalGuard()
    assert guard.check_loss("critic", torch.tensor(1.0))
    assert not guard.check_loss("critic", torch.tensor([1.0, float("inf")]))
    assert guard.check_grads("critic", net.parameters())
    _loss(net).backward()
    assert guard.check_grads("critic", net.parameters())
    net.weight.grad[0, 0] = float("nan")
    assert not guard.check_grads("critic", net.parameters())
    guard.skipped("critic", "gradient norm nan")
    guard.end_update()
    assert guard.consecutive == 1 and guard.skips["critic"] == 1


def test_clip_and_inputs_only():
    net, opt = _net()
    other = torch.nn.Parameter(torch.ones(2))
    guard = NumericalGuard()
    loss = (_loss(net, 100.0) * other).sum()
    norm = guard.step("actor", opt, loss, net.parameters(), clip=1e-3, inputs_only=True)
    assert norm > 1e-3
    assert other.grad is None
    total = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in net.parameters()]))
    assert total <= 1e-3 * 1.01


def test_stops_after_max_consecutive_bad_updates_with_the_part_named():
    net, opt = _net()
    guard = NumericalGuard(max_consecutive=3)
    logger = Logger(folder=None, output_formats=[])
    for _ in range(2):
        guard.step("world_model", opt, _loss(net, float("nan")), net.parameters(), clip=100.0)
        guard.end_update(logger)
    guard.step("world_model", opt, _loss(net), net.parameters(), clip=100.0)
    guard.end_update(logger)
    assert guard.consecutive == 0
    assert logger.name_to_value["train/nonfinite_skips"] == 2
    assert logger.name_to_value["train/nonfinite_skips_world_model"] == 2
    for _ in range(2):
        guard.step("world_model", opt, _loss(net, float("nan")), net.parameters(), clip=100.0)
        guard.step("actor", opt, _loss(net), net.parameters(), clip=100.0)
        guard.end_update(logger)
    guard.step("actor", opt, _loss(net, float("inf")), net.parameters(), clip=100.0)
    with pytest.raises(NonFiniteError, match=r"3 updates in a row.*world_model x2, actor x1.*learning rate"):
        guard.end_update(logger)
    assert logger.name_to_value["train/nonfinite_skips"] == 5


def test_rejects_bad_max_consecutive():
    with pytest.raises(ValueError, match="max_consecutive"):
        NumericalGuard(max_consecutive=0)


# -- the agent (needs the wiring) ---------------------------------------------------------------------
class HugeRewardDot(DotEnv):
    """Finite but enormous rewards: the reward loss overflows float32."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, 1e30 * (1.0 + reward), terminated, truncated, info


def _agent(env=None) -> VMBRL3:
    agent = VMBRL3(env or DotEnv(), seed=0, **FAST)
    if not isinstance(getattr(agent, "guard", None), NumericalGuard):
        pytest.skip("VMBRL3 has no NumericalGuard `guard` yet")
    return agent


def _guarded_state(agent: VMBRL3) -> dict[str, torch.Tensor]:
    policy = agent.policy
    state = {f"wm.{k}": v for k, v in policy.world_model.state_dict().items()}
    state.update({f"actor.{k}": v for k, v in policy.behavior.actor.state_dict().items()})
    state.update({f"critic.{k}": v for k, v in policy.behavior.critic.state_dict().items()})
    return {k: v.clone() for k, v in state.items() if isinstance(v, torch.Tensor)}


def _assert_state_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def _nan_reward_head(agent: VMBRL3, active) -> None:
    head = agent.policy.world_model.task_conditional.reward
    head.register_forward_hook(lambda module, inputs, output: output * float("nan") if active() else None)


def test_agent_nan_reward_head_stops_learn_with_weights_intact(caplog):
    agent = _agent()
    _nan_reward_head(agent, lambda: True)
    before = _guarded_state(agent)
    with caplog.at_level(logging.WARNING, logger="vmbrl3_sb3.agent.health"):
        with pytest.raises(NonFiniteError, match=r"5 updates in a row.*world_model"):
            agent.learn(400)
    _assert_state_equal(before, _guarded_state(agent))
    assert len(agent.policy.model_optimizer.state) == 0
    assert agent.guard.skips["world_model"] == 5
    assert "world_model" in caplog.text


def test_agent_skips_a_few_bad_updates_and_goes_on(caplog):
    agent = _agent()
    calls = {"n": 0}
    _nan_reward_head(agent, lambda: calls["n"] < 2)
    snapshots = []
    update = agent._update

    def counted(batch_size):
        snapshots.append(_guarded_state(agent))
        try:
            return update(batch_size)
        finally:
            calls["n"] += 1

    agent._update = counted
    with caplog.at_level(logging.WARNING, logger="vmbrl3_sb3.agent.health"):
        agent.learn(130)
    assert calls["n"] >= 4
    _assert_state_equal(snapshots[0], snapshots[2])
    assert agent.guard.skips["world_model"] == 2 and agent.guard.consecutive == 0
    after = _guarded_state(agent)
    assert any(not torch.equal(after[k], v) for k, v in snapshots[2].items() if k.startswith("wm."))
    assert "world_model" in caplog.text


def test_agent_enormous_rewards_stop_learn():
    agent = _agent(HugeRewardDot())
    before = {k: v.clone() for k, v in agent.policy.world_model.state_dict().items()}
    with pytest.raises(NonFiniteError, match="world_model"):
        agent.learn(400)
    for key, value in agent.policy.world_model.state_dict().items():
        assert torch.equal(value, before[key]), key
