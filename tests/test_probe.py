"""benchmarks/probe.py: the ridge probe, the state targets, states recovered by replay, one tiny run."""

import argparse

import numpy as np
import pytest

from benchmarks import probe
from benchmarks.transfer import episodes, fill
from vmbrl3_sb3.pretraining.collect import collect_dmc

pytestmark = pytest.mark.slow  # a benchmark

TASK = "DMC-cheetah-run"


def test_ridge_r2_finds_linear_information_and_only_that():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((600, 40))
    y = x[:, :3] @ rng.standard_normal((3, 2)) + 0.05 * rng.standard_normal((600, 2))
    assert probe.ridge_r2(x[:400], y[:400], x[400:], y[400:]) > 0.95
    noise = rng.standard_normal((600, 2))
    assert probe.ridge_r2(x[:400], noise[:400], x[400:], noise[400:]) < 0.1


def test_cheetah_pitch_becomes_its_sine_and_cosine():
    states = np.zeros((5, 17))
    states[:, 1] = 2 * np.pi * np.arange(5)  # whole flips: the same pose as none
    parts = probe.state_parts(TASK, states)
    assert parts["positions"].shape == (5, 9) and parts["velocities"].shape == (5, 9)
    np.testing.assert_allclose(parts["positions"][:, 2], 1.0, atol=1e-9)
    assert set(probe.state_parts("MW-drawer-open", np.zeros((3, 39)))) == {"positions", "velocities"}


@pytest.fixture(scope="module")
def cheetah(tmp_path_factory):
    folder = tmp_path_factory.mktemp("probe") / "random"
    collect_dmc(folder, tasks=["cheetah-run"], episodes_per_task=3, policy="random", max_frames=40, progress=False)
    train, test = episodes([folder], held_out=1)
    for episode in (*train, *test):
        episode["states"] = probe.replay_states(TASK, episode)
    return train, test


def test_replay_recovers_the_states_of_the_recorded_frames(cheetah):
    train, _ = cheetah
    assert train[0]["states"].shape == (21, 17)
    tampered = {**train[0], "actions": -train[0]["actions"]}
    with pytest.raises(ValueError, match="gave other frames"):
        probe.replay_states(TASK, tampered)


def test_one_run_per_setting(cheetah, tiny_checkpoint):
    import gymnasium as gym

    from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer

    train, test = cheetah
    space = gym.spaces.Box(0, 255, (3, 64, 64), np.uint8)
    buffer = SequenceReplayBuffer(21, space, gym.spaces.Box(-1, 1, (6,), np.float32), device="cpu", seed=0)
    fill(buffer, test)
    data = {"train": train, "test": test, "probe_train": train, "windows": buffer.sample(4, 10)}
    args = argparse.Namespace(pretrained=str(tiny_checkpoint), size="tiny", batch_size=4, batch_length=10,
                              context=5, evals=[0, 3], warmup=2, checkpoints={})
    default = probe.run(TASK, "default", 0, data, args)
    fixed = probe.run(TASK, "encoder_fixed", 0, data, args)
    for result in (default, fixed):
        assert [e["updates"] for e in result["evals"]] == [0, 3]
        assert {f"r2_{p}_{r}" for p in ("positions", "velocities") for r in probe.REPRESENTATIONS} <= set(
            result["evals"][-1])
    assert default["evals"][0]["token_drift"] > 0  # the warm-up ran before the first probe
    assert default["evals"][-1]["token_drift"] != default["evals"][0]["token_drift"]  # fine-tuned on
    assert fixed["evals"][-1]["token_drift"] == fixed["evals"][0]["token_drift"] > 0  # fixed after the warm-up
    cold = probe.run(TASK, "no_encoder_warmup", 0, data, args)
    assert cold["evals"][0]["token_drift"] == 0 < cold["evals"][-1]["token_drift"]
    summary = probe.summarize([default, fixed])
    assert summary[TASK]["default"]["curve"][-1]["seeds"] == 1


def test_cached_only_runs_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("sys.argv", ["probe", "--cached-only", "--work", str(tmp_path), "--out",
                                     str(tmp_path / "probe.json")])
    with pytest.raises(SystemExit):
        probe.main()
    assert "no probe runs" in capsys.readouterr().err
    assert not (tmp_path / "probe.json").exists() and not (tmp_path / "DMC-cheetah-run").exists()
