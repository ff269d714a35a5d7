"""benchmarks.study.reach: Meta-world's own step info tells a policy that reaches and opens the drawer from one that
never moves; a finished Meta-world run's reach.json holds the evaluation's own episodes and reaches the report and
save_runs; runs it cannot measure are named."""

import json

import numpy as np
import pytest
from metaworld.policies import SawyerDrawerOpenV3Policy
from tiny_train import finished_runs

from benchmarks.study.final_policy import nothing_to_do
from benchmarks.study.reach import episode_reach, is_metaworld
from benchmarks.study.reach import main as reach_main
from benchmarks.study.save_runs import RUN_FILES
from benchmarks.study.summary import DIAGNOSTICS_FILES, REACH_FILE, REACH_KEYS, measured
from vmbrl3_sb3.app.envs import make_env
from vmbrl3_sb3.app.evaluation import evaluate, load_for_env
from vmbrl3_sb3.common.zoo import sha256_of


def episode_infos(env, act) -> list[dict]:
    """Every step's info of one episode from ``env.reset(seed=0)``, ``act`` choosing from the 39-number state."""
    _, info = env.reset(seed=0)
    infos, done = [], False
    while not done:
        _, _, terminated, truncated, info = env.step(act(info["state"]))
        infos.append(info)
        done = terminated or truncated
    return infos


def test_the_scripted_policy_reaches_and_opens_the_drawer_and_standing_still_does_neither():
    env = make_env("MW-drawer-open")
    try:
        expert = episode_reach(episode_infos(env, SawyerDrawerOpenV3Policy().get_action))
        still = episode_reach(episode_infos(env, lambda state: np.zeros(4)))
    finally:
        env.close()
    assert still["object_to_goal_start"] == pytest.approx(expert["object_to_goal_start"])  # the same start
    assert 0.1 < expert["object_to_goal_start"] < 0.3  # Meta-world's drawer opens 0.2 m
    assert expert["near_object_steps"] > 0 and expert["object_progress"] > 0.8
    assert still["near_object_steps"] == 0 and still["object_progress"] < 0.05
    with pytest.raises(ValueError, match="not a Meta-world task's"):
        episode_reach([{"success": False}])
    with pytest.raises(ValueError, match="no steps"):
        episode_reach([])
    assert is_metaworld("MW-drawer-open") and not is_metaworld("DMC-cheetah-run")


def test_a_diagnostic_is_redone_when_its_final_model_or_episodes_change(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    assert nothing_to_do(run, REACH_FILE, 2) == "run: not finished here (no final_model.zip), nothing to measure"
    (run / "final_model.zip").write_bytes(b"model")
    assert nothing_to_do(run, REACH_FILE, 2) is None  # no file yet
    sha = sha256_of(run / "final_model.zip")
    (run / REACH_FILE).write_text(json.dumps({"episodes": [{}, {}], "model_sha256": sha}))
    assert nothing_to_do(run, REACH_FILE, 2) == "run: up to date"
    assert nothing_to_do(run, REACH_FILE, 3) is None  # more episodes asked
    (run / "final_model.zip").write_bytes(b"trained on")
    assert nothing_to_do(run, REACH_FILE, 2) is None  # another final model
    (run / REACH_FILE).write_text("{")
    assert nothing_to_do(run, REACH_FILE, 2) is None  # an unreadable file is measured again


@pytest.mark.slow
def test_a_finished_metaworld_run_gets_its_evaluations_reach(tmp_path, capsys):
    runs = tmp_path / "runs"
    drawer, dot = finished_runs(runs, "MW-drawer-open", 20)

    assert reach_main(["--runs-dir", str(runs), "--episodes", "1"]) == 0
    printed = capsys.readouterr().out
    assert f"{dot.name}: tests.envs:DotEnv is not a Meta-world task, nothing to measure" in printed
    assert not (dot / REACH_FILE).exists()
    record = json.loads((drawer / REACH_FILE).read_text())
    (episode,) = record["episodes"]
    assert record["num_timesteps"] == 20 and record["env"] == "MW-drawer-open"
    assert record["near_object_episodes"] == float(episode["near_object_steps"] > 0)
    assert record["object_progress"] == episode["object_progress"] and 0.0 <= episode["object_progress"] <= 1.0
    assert episode["object_to_goal_min"] <= episode["object_to_goal_start"]
    # The episode is the evaluation's first: the same seed, the same deterministic actions, the same return.
    model, env, _ = load_for_env(drawer / "final_model.zip", device="cpu")
    try:
        result = evaluate(model, env, episodes=1)
    finally:
        env.close()
    assert result["returns"] == [episode["return"]] and result["successes"] == [episode["success"]]

    # The report's final_train and save_runs read the file; a rerun skips it until the final model changes.
    assert REACH_FILE in RUN_FILES and (REACH_FILE, REACH_KEYS) in DIAGNOSTICS_FILES
    assert measured(drawer, REACH_FILE, REACH_KEYS) == {k: record[k] for k in REACH_KEYS}
    assert reach_main(["--runs-dir", str(runs), "--episodes", "1"]) == 0
    assert f"{drawer.name}: up to date" in capsys.readouterr().out
    (drawer / "final_model.zip").rename(drawer / "moved.zip")
    assert reach_main(["--runs-dir", str(runs), "--episodes", "1"]) == 0
    assert f"{drawer.name}: not finished here (no final_model.zip), nothing to measure" in capsys.readouterr().out
