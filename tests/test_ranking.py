"""``benchmarks.study.ranking``: the pre-registered rank-sum rule a screen decides by, on hand-made summaries and
through the study's report."""

import json

import pytest
from study_runs import fake_run

from benchmarks.study.ranking import last_common_frames, places, rank_arms
from benchmarks.study.sample_efficiency import main


def _arm(frames: list[float], mean: list[float], complete: bool = True) -> dict:
    return {"curve": {"frames": frames, "mean": mean}, "seeds": [0, 1], "seeds_complete": 2 if complete else 1,
            "seeds_in_curve": [0, 1] if complete else [0], "frames_common": frames[-1], "frames_budget": 8000}


def _task(metric: str, arms: dict[str, dict], returns: dict[str, dict] | None = None) -> dict:
    task = {"metric": metric, "variants": arms}
    if returns is not None:
        task["return"] = {"metric": "return", "variants": returns}
    return task


F = [2000.0, 4000.0, 6000.0, 8000.0]


def test_places_share_the_mean_place_on_ties():
    assert places({"a": 3.0, "b": 1.0, "c": 2.0}) == {"a": 1.0, "b": 3.0, "c": 2.0}
    assert places({"a": 1.0, "b": 1.0, "c": 0.0}) == {"a": 1.5, "b": 1.5, "c": 3.0}


def test_the_late_score_averages_the_last_evaluations_and_the_lowest_rank_sum_wins():
    tasks = {
        "T1": _task("return", {"x": _arm(F, [0, 0, 10, 30]), "y": _arm(F, [0, 40, 20, 10]),
                               "z": _arm(F, [5, 5, 5, 5])}),  # last two: x 20, y 15, z 5
        "T2": _task("return", {"x": _arm(F, [0, 0, 1, 2]), "y": _arm(F, [9, 9, 3, 3]),
                               "z": _arm(F, [0, 0, 2, 1])}),  # y 3, x and z 1.5 (tied)
    }
    ranking = rank_arms(tasks, ["T1", "T2"], planned_complete=True, last=2, target="z")
    assert ranking["tasks"]["T1"]["scores"] == pytest.approx({"x": 20.0, "y": 15.0, "z": 5.0})
    assert ranking["tasks"]["T1"]["frames"] == [6000.0, 8000.0]
    assert ranking["tasks"]["T2"]["ranks"] == {"x": 2.5, "y": 1.0, "z": 2.5}
    assert ranking["rank_sum"] == {"x": 3.5, "y": 3.0, "z": 5.5}
    assert ranking["order"] == ["y", "x", "z"] and ranking["winner"] == "y" and ranking["complete"]
    # the last evaluation only: T1 x 30, y 10, z 5; T2 y 3, x 2, z 1 -> x and y tie at 3, x better on T1
    one = rank_arms(tasks, ["T1", "T2"], planned_complete=True, last=1)
    assert one["rank_sum"] == {"x": 3.0, "y": 3.0, "z": 6.0} and one["order"] == ["x", "y", "z"]
    # the same tie broken by the first task of the study's order
    assert rank_arms(tasks, ["T2", "T1"], planned_complete=True, last=1)["order"] == ["y", "x", "z"]


def test_a_success_rate_no_arm_reached_ranks_by_the_return():
    zero = {"x": _arm(F, [0, 0, 0, 0]), "y": _arm(F, [0, 0, 0, 0])}
    tasks = {"MW": _task("success rate", zero, returns={"x": _arm(F, [1, 2, 3, 4]), "y": _arm(F, [4, 3, 2, 1])})}
    task = rank_arms(tasks, ["MW"], planned_complete=True)["tasks"]["MW"]
    assert task["metric"] == "return" and task["ranks"] == {"x": 1.0, "y": 2.0}
    some = {"x": _arm(F, [0, 0, 0, 0]), "y": _arm(F, [0, 0, 0, 0.2])}  # one success: the success rate decides
    tasks = {"MW": _task("success rate", some, returns={"x": _arm(F, [1, 2, 3, 4]), "y": _arm(F, [4, 3, 2, 1])})}
    task = rank_arms(tasks, ["MW"], planned_complete=True)["tasks"]["MW"]
    assert task["metric"] == "success rate" and task["ranks"] == {"x": 2.0, "y": 1.0}


def test_a_partial_ranking_is_provisional_and_scores_every_arm_at_the_same_frames():
    tasks = {"T": _task("return", {"x": _arm(F, [1, 2, 3, 4]), "y": _arm(F[:2], [5, 6], complete=False)})}
    ranking = rank_arms(tasks, ["T"], planned_complete=False)
    assert ranking["tasks"]["T"]["frames"] == [2000.0, 4000.0]  # y reached 4000 frames: x is scored there too
    assert ranking["tasks"]["T"]["scores"] == pytest.approx({"x": 1.5, "y": 5.5})
    assert not ranking["complete"] and not ranking["tasks"]["T"]["complete"]
    assert ranking["tasks"]["T"]["seeds"] == {"x": 2, "y": 1}  # the seeds the scored curves are over
    assert last_common_frames([{"frames": [0, 5, 10]}, {"frames": [0, 5]}], 3) == [0.0, 5.0]


def test_only_arms_on_every_task_are_ranked():
    tasks = {"A": _task("return", {"x": _arm(F, [1] * 4), "y": _arm(F, [2] * 4), "n": _arm(F, [9] * 4)}),
             "B": _task("return", {"x": _arm(F, [2] * 4), "y": _arm(F, [1] * 4)})}
    ranking = rank_arms(tasks, ["A", "B"], planned_complete=True)
    assert ranking["tasks"]["A"]["ranks"] == {"x": 2.0, "y": 1.0}  # n, better than both, is left out
    assert ranking["not_ranked"] == {"n": ["A"]} and ranking["order"] == ["y", "x"]
    assert rank_arms({"A": _task("return", {"x": _arm(F, [1] * 4)})}, ["A"], planned_complete=True) is None


@pytest.mark.slow  # the study's report
def test_the_report_ranks_the_arms(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    dmc, mw = "DMC-cheetah-run", "MW-drawer-open"
    for seed in (0, 1):
        fake_run(runs, dmc, "vmbrl3", seed, [1.0, 2.0, 3.0, 4.0], True, False)  # last two 3.5
        fake_run(runs, dmc, "scratch", seed, [1.0, 2.0, 5.0, 6.0], True, False)  # 5.5
        fake_run(runs, dmc, "naive_finetune", seed, [0.0, 0.0, 9.0, 9.0], True, False)  # DMC only: not ranked
        fake_run(runs, mw, "vmbrl3", seed, [0.0] * 4, True, True, returns=[100.0, 200.0, 300.0, 400.0])
        fake_run(runs, mw, "scratch", seed, [0.0] * 4, True, True, returns=[100.0, 100.0, 100.0, 200.0])
    argv = ["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", dmc, mw, "--variants",
            "vmbrl3", "scratch", "naive_finetune", "--arm-tasks", f"naive_finetune={dmc}", "--seeds", "0", "1",
            "--steps", "4000", "--eval-freq", "1000"]
    assert main(argv) == 0
    ranking = json.loads(out.read_text())["ranking"]
    assert ranking["tasks"][mw]["metric"] == "return"  # no success anywhere
    assert ranking["rank_sum"] == {"scratch": 3.0, "vmbrl3": 3.0}
    assert ranking["winner"] == "scratch" and ranking["complete"]  # the tie goes to the first task's better arm
    assert ranking["not_ranked"] == {"naive_finetune": [dmc]}
    assert "ranking by rank sum over the last 2 evaluations (final): scratch 3, vmbrl3 3" in capsys.readouterr().out

    (runs / f"{mw}_scratch_s1" / "final_model.zip").unlink()  # a run not complete: provisional
    assert main(argv) == 0
    assert json.loads(out.read_text())["ranking"]["complete"] is False
    assert "(provisional: runs incomplete)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([*argv, "--rank-last", "0"])
    assert "--rank-last must be positive, got 0" in capsys.readouterr().err
