"""benchmarks.study.table: a study report's Markdown tables carry the report's figures, row by row."""

import json

import pytest
from study_runs import fake_run

from benchmarks.study.sample_efficiency import main as study_main
from benchmarks.study.table import main, markers

pytestmark = pytest.mark.slow  # a benchmark


def test_the_tables_carry_the_reports_figures(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    dmc, mw = "DMC-cheetah-run", "MW-drawer-open"
    for seed in (0, 1):
        fake_run(runs, dmc, "scratch", seed, [0.0, 10.0, 20.0, 40.0], True, False)
        fake_run(runs, dmc, "vmbrl3", seed, [0.0, 40.0 + seed, 60.0, 80.0], True, False)
    (runs / f"{dmc}_vmbrl3_s0" / "representation.json").write_text(json.dumps(
        {"token_drift": 1.25, "task_agnostic_r2_pretrained": 0.5, "task_agnostic_r2": -0.25,
         "task_agnostic_reliance": 0.001}))
    for seed, flipped, upright in ((0, 0.5, 30.0), (1, 1.0, None)):  # as benchmarks.study.posture writes it
        (runs / f"{dmc}_scratch_s{seed}" / "posture.json").write_text(json.dumps(
            {"upside_down_episodes": flipped, "return_upright_mean": upright}))
    (runs / f"{dmc}_scratch_s1" / "carried.json").write_text(json.dumps([{  # as vmbrl3 unpack records it
        "num_timesteps": 2000, "frames_identical_fraction": 1.0, "episodes_diverged": 0,
        "packed": {"machine": {"cpu_model": "CPU A"}}, "unpacked": {"machine": {"cpu_model": "CPU B"}}}]))
    fake_run(runs, dmc, "scratch", 2, [0.0, 10.0], False, False)  # just started: outside scratch's figures
    fake_run(runs, mw, "scratch", 0, [0.0, 0.2, 0.2, 0.4], False, True, returns=[10.0, 20.0, 30.0, 40.0])
    fake_run(runs, mw, "vmbrl3", 0, [0.0, 0.4, 0.6], False, True, returns=[10.0, 30.0, 50.0])
    (runs / f"{mw}_vmbrl3_s0" / "reach.json").write_text(json.dumps(  # as benchmarks.study.reach writes it
        {"near_object_episodes": 0.3, "object_progress": 0.25}))
    assert study_main(["--aggregate-only", "--runs-dir", str(runs), "--out", str(out), "--tasks", dmc, mw,
                       "--variants", "vmbrl3", "scratch", "--seeds", "0", "1", "2", "--steps", "4000",
                       "--eval-freq", "1000"]) == 0
    capsys.readouterr()

    assert main([str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("4 of 12 runs complete (4000 agent steps each, `small`)")
    left = json.loads(out.read_text())["status"]["remaining"]["steps"]  # no ledger, so no pace: steps only
    # DMC: scratch s2 2,000 and vmbrl3 s2 4,000 left; MW: vmbrl3 s0 1,000 and four runs not started
    assert left == 23000 and text.splitlines()[0].endswith(f"; left: {left:,} agent steps, pace not measured yet")
    assert (f"Carried to another machine (`vmbrl3 unpack`): `{dmc}_scratch_s1` at step 2000 (CPU A to CPU B, 100.0% "
            "of the replay's frames identical, 0 episodes re-simulated)") in text
    assert f"**{dmc}, return** (target: `scratch`'s final mean 40 at 8k frames, 2 seeds, unfinished)" in text
    assert ("An arm's figures are over its complete seeds while it has any; not yet in them: `scratch` seed 2 at 4k "
            "frames (latest 10).") in text
    vmbrl3 = next(line for line in text.splitlines() if line.startswith("| `vmbrl3`"))  # DMC's, the first task
    assert vmbrl3.startswith("| `vmbrl3` | 2 (2) | 8k | 80 [80, 80] | 80 | 4k | 2.00 (2.00, 2.00) | never |")
    assert vmbrl3.endswith("| 1.25 | 0.5 | -0.25 | 0.001 | - | - |")  # the one seed measured; no posture
    scratch = next(line for line in text.splitlines() if line.startswith("| `scratch`"))
    assert scratch.startswith("| `scratch` | 3 (2) | 8k | 40 [40, 40] |")
    # The mean over seeds of the episodes upside down; the return upright of the one seed that had such episodes.
    assert scratch.endswith("| - | - | - | - | 0.75 | 30 |")
    assert "| 4k | 40.5 [40, 41] | 10 [10, 10] |" in text  # the curves: mean [band] per arm
    # Meta-world: the success rate with its fixed level, then the return; the unfinished target says so
    assert f"**{mw}, success rate** (target: `scratch`'s final mean 0.4 at 8k frames, 1 seed, unfinished)" in text
    assert f"**{mw}, return**" in text and "frames to 0.5" in text
    assert "| 8k |  | 0.4 [0.4, 0.4] |" in text  # vmbrl3 stopped at 6k frames: a blank cell
    # A diagnostic no arm of a task has gets no column: no progress.csv here, no posture on Meta-world, no reach
    # on DMC; the Meta-world arm without a reach.json shows a dash.
    heads = [line for line in text.splitlines() if line.startswith("| arm |")]
    assert len(heads) == 3 and not any("reward loss" in h or "actor entropy" in h for h in heads)
    assert "episodes upside down" in heads[0] and "episodes near the object" not in heads[0]
    assert all(h.endswith("| episodes near the object | object's progress to goal |") for h in heads[1:])
    mw_rows = [line for line in text.split(f"**{mw}, success rate**")[1].splitlines() if line.startswith("| `")]
    assert [r.endswith("| 0.3 | 0.25 |") for r in mw_rows if r.startswith("| `vmbrl3`")] == [True, True]
    assert all(r.endswith("| - | - |") for r in mw_rows if r.startswith("| `scratch`"))


def test_a_file_that_is_no_report_is_named(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main([str(bad)]) == 2
    assert f"{bad} is not a readable study report" in capsys.readouterr().err


def test_into_writes_between_the_reports_markers_only(tmp_path, capsys):
    report = tmp_path / "se.json"
    report.write_text(json.dumps({"status": {"complete": 1, "total": 2}, "budget": {"steps": 10, "size": "tiny"},
                                  "commits": {}, "tasks": {}}))
    readme = tmp_path / "README.md"
    begin, end = markers(report.as_posix())
    readme.write_text(f"# A\nbefore\n{begin}\nold tables\n{end}\nafter\n")
    assert main([str(report), "--into", str(readme)]) == 0
    tables = "1 of 2 runs complete (10 agent steps each, `tiny`)\n"  # no tasks yet, no commits
    assert readme.read_text() == f"# A\nbefore\n{begin}\n{tables}{end}\nafter\n"
    assert main([str(report), "--into", str(readme)]) == 0  # again: the same file
    assert readme.read_text().count("runs complete") == 1

    other = tmp_path / "OTHER.md"
    other.write_text("no markers\n")
    assert main([str(report), "--into", str(other)]) == 2
    assert "add them where the tables go" in capsys.readouterr().err and other.read_text() == "no markers\n"
