"""benchmarks.study.posture: a torso on its back is told from an upright one in real cheetah physics; a finished
DMC run's posture.json holds the evaluation's own episodes and reaches the report and save_runs; runs it cannot
measure are named."""

import json
import math

import numpy as np
import pytest
from envs import DotEnv
from tiny_train import finished_runs

from benchmarks.study.posture import has_pitch, is_upside_down, physics_of, pitch_of, wrapped
from benchmarks.study.posture import main as posture_main
from benchmarks.study.save_runs import RUN_FILES
from benchmarks.study.summary import DIAGNOSTICS_FILES, POSTURE_FILE, POSTURE_KEYS, measured
from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.app.envs import make_env
from vmbrl3_sb3.app.evaluation import evaluate, load_for_env


def test_pitch_wraps_whole_turns():
    assert wrapped(0.0) == 0.0 and wrapped(math.pi) == pytest.approx(math.pi)
    assert wrapped(2 * math.pi + 0.25) == pytest.approx(0.25) and wrapped(-2 * math.pi - 0.25) == pytest.approx(-0.25)
    assert not is_upside_down(0.3) and not is_upside_down(-1.5) and not is_upside_down(4 * math.pi + 1.0)
    assert is_upside_down(math.pi) and is_upside_down(-1.7) and is_upside_down(2 * math.pi + 2.0)


def test_a_cheetah_on_its_back_is_upside_down():
    env = make_env("DMC-cheetah-run")
    try:
        env.reset(seed=0)
        physics = physics_of(env)
        assert not is_upside_down(pitch_of(physics))
        with physics.reset_context():
            physics.named.data.qpos["rooty"] = math.pi
        assert is_upside_down(pitch_of(physics))
    finally:
        env.close()
    assert physics_of(DotEnv()) is None  # no dm_control body: nothing to measure
    assert has_pitch("DMC-cheetah-run") and has_pitch("DMC-walker-walk") and has_pitch("DMC-hopper-hop")
    assert not has_pitch("DMC-finger-spin") and not has_pitch("MW-drawer-open") and not has_pitch("tests.envs:DotEnv")


class ToldDotEnv(DotEnv):
    """DotEnv whose step's info tells its step count."""

    def step(self, action):
        obs, reward, terminated, truncated, _ = super().step(action)
        return obs, reward, terminated, truncated, {"t": self._t}


def test_evaluate_shows_every_step_to_on_step_with_its_episode_env_and_info():
    envs = [ToldDotEnv(), ToldDotEnv()]
    model = VMBRL3(envs[0], size="tiny", seed=0, device="cpu")
    seen: list[tuple[int, int]] = []

    def on_step(episode, env, info):
        seen.append((episode, next(i for i, e in enumerate(envs) if e is env)))
        assert env._t == sum(k == episode for k, _ in seen)  # after the step, before a finished episode's reset
        assert info == {"t": env._t}  # the step's own info

    result = evaluate(model, envs, episodes=3, on_step=on_step)
    steps = [sum(1 for k, _ in seen if k == episode) for episode in range(3)]
    assert steps == result["lengths"] and all(n > 0 for n in steps)
    assert {i for k, i in seen if k == 0} == {0} and {i for k, i in seen if k == 1} == {1}  # one env per episode
    assert evaluate(model, envs, episodes=3)["returns"] == result["returns"]  # watching changes nothing


@pytest.mark.slow
def test_a_finished_cheetah_run_gets_its_evaluations_posture(tmp_path, capsys, monkeypatch):
    runs = tmp_path / "runs"
    cheetah, dot = finished_runs(runs, "DMC-cheetah-run", 120)

    assert posture_main(["--runs-dir", str(runs), "--episodes", "1"]) == 0
    printed = capsys.readouterr().out
    assert f"{dot.name}: tests.envs:DotEnv has no planar body (cheetah, walker, hopper), nothing to measure" in printed
    assert not (dot / POSTURE_FILE).exists()
    record = json.loads((cheetah / POSTURE_FILE).read_text())
    (episode,) = record["episodes"]
    assert record["num_timesteps"] == 120 and record["upside_down_episodes"] in (0.0, 1.0)
    assert 0.0 <= episode["upside_down_steps"] <= 1.0
    assert (record["upside_down_episodes"] == 1.0) == (episode["upside_down_steps"] > 0.5)
    flipped = record["upside_down_episodes"] == 1.0  # the one episode's return is on the side it fell on
    assert (record["return_upright_mean"], record["return_upside_down_mean"]) == (
        (None, episode["return"]) if flipped else (episode["return"], None))
    # The episode is the evaluation's first: the same seed, the same deterministic actions, the same return.
    model, env, _ = load_for_env(cheetah / "final_model.zip", device="cpu")
    try:
        assert evaluate(model, env, episodes=1)["returns"] == [episode["return"]]
    finally:
        env.close()

    # The report's final_train and save_runs read the file; a rerun skips it until the final model changes.
    assert POSTURE_FILE in RUN_FILES and (POSTURE_FILE, POSTURE_KEYS) in DIAGNOSTICS_FILES
    assert measured(cheetah, POSTURE_FILE, POSTURE_KEYS) == {  # the report leaves out the side with no episode
        k: record[k] for k in ("upside_down_episodes", "return_upright_mean") if record[k] is not None}
    assert posture_main(["--runs-dir", str(runs), "--episodes", "1"]) == 0
    assert f"{cheetah.name}: up to date" in capsys.readouterr().out
    (cheetah / "final_model.zip").rename(cheetah / "moved.zip")
    assert posture_main(["--runs-dir", str(runs), "--episodes", "1"]) == 0
    assert f"{cheetah.name}: not finished here (no final_model.zip), nothing to measure" in capsys.readouterr().out
    assert np.isfinite(record["return_mean"])


def test_a_run_it_cannot_read_is_named_and_the_others_measured(tmp_path, capsys):
    runs = tmp_path / "runs"
    for name, config in (("a_broken", "env: [DMC-cheetah-run\n"), ("b_dot", "env: tests.envs:DotEnv\n")):
        (runs / name).mkdir(parents=True)
        (runs / name / "config.yml").write_text(config)
    assert posture_main(["--runs-dir", str(runs)]) == 1
    out, err = capsys.readouterr()
    assert err.startswith("a_broken: ") and "b_dot: tests.envs:DotEnv has no planar body" in out
    with pytest.raises(SystemExit):
        posture_main(["--runs-dir", str(runs), "--episodes", "0"])
    assert "--episodes 0: give at least 1" in capsys.readouterr().err
