"""The study's scheduler (``benchmarks.study.runner``): ``--workers`` on stand-in runs (plan order, signals, time
limits), the runs-dir lock, the steal meter, and tiny studies end to end (a time limit, two workers)."""

import datetime
import fcntl
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from study_runs import DOT, ROOT, TINY, invocations, ledger_of, notes_of, stand_in_runs

import benchmarks.study.runner as study_runner
from benchmarks.study.sample_efficiency import StudyLock, StudyLocked, main

pytestmark = pytest.mark.slow  # a benchmark


# ------------------------------------------------------------------------------------------ --workers, on stand-ins

def _stand_in_argv(runs: Path, out: Path, *more: str) -> list[str]:
    return ["--tasks", DOT, "--variants", "vmbrl3", "scratch", "naive_finetune", "--seeds", "0", "--steps", "200",
            "--eval-freq", "100", "--runs-dir", str(runs), "--out", str(out), *more]


def test_workers_fill_free_slots_in_plan_order_and_hold_the_lock(tmp_path, monkeypatch):
    runs, notes = tmp_path / "runs", tmp_path / "notes"
    stand_in_runs(monkeypatch, notes, runs, {"vmbrl3": 4.0, "scratch": 0.3, "naive_finetune": 0.3})
    assert main(_stand_in_argv(runs, tmp_path / "se.json", "--workers", "2", "--threads", "3")) == 0
    vmbrl3, scratch, naive = (notes_of(notes / v) for v in ("vmbrl3", "scratch", "naive_finetune"))
    start = "start threads=3 lock=held inherited=True"  # OMP_NUM_THREADS=--threads; the study holds the lock
    assert all(start in n and "end" in n for n in (vmbrl3, scratch, naive)), (vmbrl3, scratch, naive)
    assert vmbrl3[start][0] < scratch["end"][0] and scratch[start][0] < vmbrl3["end"][0]  # the first two at once
    assert scratch["end"][0] < naive[start][0] < vmbrl3["end"][0]  # the third in the slot the second freed
    ledger = ledger_of(runs)
    session = ledger["sessions"][-1]
    assert session["workers"] == 2 and session["threads"] == 3 and session["runs_started"] == 3
    for entry in ledger["runs"].values():
        (record,) = entry["invocations"]
        assert record["exit_code"] == 0 and record["stopped_by"] is None and record["error_tail"] is None
        assert record["command"].startswith("OMP_NUM_THREADS=3 python -c ")
    assert ledger["runs"]["tests.envs-DotEnv_vmbrl3_s0"]["invocations"][0]["wall_seconds"] >= 4.0
    lines = (runs / ".study.lock").read_text().splitlines()
    assert lines[0] == str(os.getpid()) and "--workers 2" in lines[1]
    with open(runs / ".study.lock") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released: raises BlockingIOError if not


def _send_when(conditions: list, signum: int) -> threading.Thread:
    """In a thread: for each condition, wait (at most 60 s) until it holds, then send ``signum`` to this process."""

    def send() -> None:
        for condition in conditions:
            limit = time.monotonic() + 60
            while not condition():
                if time.monotonic() > limit:
                    return
                time.sleep(0.05)
            os.kill(os.getpid(), signum)

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    return thread


def test_workers_ctrl_c_reaches_every_running_run_once_and_a_second_kills(tmp_path, monkeypatch):
    runs, notes = tmp_path / "runs", tmp_path / "notes"
    stand_in_runs(monkeypatch, notes, runs, dict.fromkeys(("vmbrl3", "scratch", "naive_finetune"), 60.0))
    both = [notes / "vmbrl3", notes / "scratch"]

    def started():
        return all(any(k.startswith("start") for k in notes_of(p)) for p in both)

    thread = _send_when([started, lambda: all("SIGINT" in notes_of(p) for p in both)], signal.SIGINT)
    begin = time.monotonic()
    assert main(_stand_in_argv(runs, tmp_path / "se.json", "--workers", "2")) == 130
    thread.join(5)
    assert time.monotonic() - begin < 30  # killed on the second Ctrl-C, not at the end of their 60 s
    for path in both:
        events = notes_of(path)
        assert len(events["SIGINT"]) == 1 and "SIGTERM" not in events and "end" not in events, events
    ledger = ledger_of(runs)
    assert set(ledger["runs"]) == {"tests.envs-DotEnv_vmbrl3_s0", "tests.envs-DotEnv_scratch_s0"}  # none new
    for entry in ledger["runs"].values():
        (record,) = entry["invocations"]
        assert record["exit_code"] == -signal.SIGKILL and record["stopped_by"] == "SIGINT"
        assert record["error_tail"] is None  # our own SIGKILL after a stop is no failure
    assert ledger["sessions"][-1]["stopped_by"] == "SIGINT" and not (notes / "naive_finetune").exists()


def test_workers_time_limit_sends_sigterm_once_then_sigkill_after_the_grace(tmp_path, monkeypatch):
    runs, notes = tmp_path / "runs", tmp_path / "notes"
    stand_in_runs(monkeypatch, notes, runs, dict.fromkeys(("vmbrl3", "scratch", "naive_finetune"), 60.0))
    assert study_runner.STOP_GRACE_S == 900.0  # room for vmbrl3 train to finish its episode and write a checkpoint
    monkeypatch.setattr(study_runner, "STOP_GRACE_S", 1.0)
    assert main(_stand_in_argv(runs, tmp_path / "se.json", "--workers", "2", "--time-limit", "0.05")) == 0
    ledger = ledger_of(runs)
    assert len(ledger["runs"]) == 2 and ledger["sessions"][-1]["stopped_by"] == "time limit"
    for variant in ("vmbrl3", "scratch"):
        events = notes_of(notes / variant)
        assert len(events["SIGTERM"]) == 1 and "SIGINT" not in events and "end" not in events, events
        assert events["SIGTERM"][0] - events[next(k for k in events if k.startswith("start"))][0] < 10
        (record,) = ledger["runs"][f"tests.envs-DotEnv_{variant}_s0"]["invocations"]
        assert record["exit_code"] == -signal.SIGKILL and record["stopped_by"] == "time limit"
        assert 4.0 <= record["wall_seconds"] < 30  # 3 s limit + 1 s grace, not the 60 s sleep


def test_no_run_starts_with_less_than_min_left_of_the_time_limit(tmp_path, monkeypatch, capsys):
    runs, notes = tmp_path / "runs", tmp_path / "notes"
    stand_in_runs(monkeypatch, notes, runs, {"vmbrl3": 1.0, "scratch": 0.3, "naive_finetune": 0.3})
    # --min-left above the whole limit: the first fill starts both slots all the same; the third run waits.
    argv = _stand_in_argv(runs, tmp_path / "se.json", "--workers", "2", "--time-limit", "0.2", "--min-left", "1")
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "tests.envs-DotEnv_naive_finetune_s0: not started, " in printed and "(--min-left 1)" in printed
    assert "time limit reached; run the same command again to go on" in printed
    assert all("end" in notes_of(notes / v) for v in ("vmbrl3", "scratch")) and not (notes / "naive_finetune").exists()
    ledger = ledger_of(runs)
    session = ledger["sessions"][-1]
    assert session["stopped_by"] == "time limit" and session["runs_started"] == 2 and session["seconds"] < 10
    for entry in ledger["runs"].values():
        assert [r["stopped_by"] for r in entry["invocations"]] == [None]  # both ran to their end, unstopped

    assert main([*argv[:-2], "--min-left", "0"]) == 0  # 0: runs start until the limit
    assert "end" in notes_of(notes / "naive_finetune") and ledger_of(runs)["sessions"][-1]["stopped_by"] is None


# ------------------------------------------------------------------------------------------ the runs-dir lock


def test_a_held_runs_dir_lock_stops_a_second_study(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    with open(runs / ".study.lock", "w") as held:  # another study, as this process
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write(f"{os.getpid()}\npython -m benchmarks.sample_efficiency --seeds 7\n")
        held.flush()
        argv = ["--tasks", DOT, "--seeds", "0", "--runs-dir", str(runs), "--out", str(tmp_path / "se.json")]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"--runs-dir {runs} is in use by another study (pid {os.getpid()}: python -m " in err
        assert "wait for it, stop it, or use another --runs-dir" in err
        assert not (runs / "ledger.json").exists() and not (tmp_path / "se.json").exists()  # nothing ran
        with pytest.raises(StudyLocked, match="--seeds 7"):
            StudyLock(runs, "second").acquire()
    with StudyLock(runs, "mine") as lock:  # free again once the holder closed it
        assert (runs / ".study.lock").read_text() == f"{os.getpid()}\nmine\n" and lock.fd is not None
    assert lock.fd is None


def test_a_lock_whose_holder_died_says_so(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    with open(runs / ".study.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write("2147483646\n")  # no such process: its runs, which inherit the lock, still hold it
        held.flush()
        with pytest.raises(StudyLocked, match="pid 2147483646, no longer running: the training runs it started"):
            StudyLock(runs, "second").acquire()


# ------------------------------------------------------------------------------------------ --workers, end to end


def _tiny_argv(runs: Path, out: Path, checkpoint: Path, *more: str, variants=("vmbrl3", "scratch")) -> list[str]:
    return ["--tasks", DOT, "--variants", *variants, "--seeds", "0", "--steps", "200", "--eval-freq", "100",
            "--eval-episodes", "1", "--pretrained", str(checkpoint), "--runs-dir", str(runs), "--out", str(out),
            *TINY, *more]


def _started(record: dict) -> float:
    return datetime.datetime.fromisoformat(record["started"]).timestamp()


def _logs(runs: Path) -> str:
    """The last lines of every run's log: what a failed assertion of a real study prints."""
    return "\n".join(f"== {log.name}\n" + "\n".join(log.read_text(errors="replace").splitlines()[-15:])
                     for log in sorted((runs / "logs").glob("*.log")))


def _time_up_once_all_train(study: study_runner.Study) -> bool:
    """The time limit, reached the moment every worker's run has evaluated its untrained policy: each run is then
    inside ``learn``, with its stop handler in place (a stop during its imports would end it without a checkpoint)."""
    return len(study.running) == study.workers and all(
        (run.planned.run_dir / "evaluations.npz").is_file() for run in study.running)


def test_tiny_study_two_workers_stop_at_time_limit_resume_match_one_worker_and_skip_finished(
        tmp_path, tiny_checkpoint, monkeypatch):
    monkeypatch.chdir(ROOT)  # tests.envs:DotEnv imports from the repository root
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    argv = _tiny_argv(runs, out, tiny_checkpoint, "--workers", "2")
    names = ("tests.envs-DotEnv_vmbrl3_s0", "tests.envs-DotEnv_scratch_s0")

    with monkeypatch.context() as clock:  # the limit's minutes on the real clock: the stand-in tests above
        clock.setattr(study_runner.Study, "_time_up", _time_up_once_all_train)
        assert main([*argv, "--time-limit", "60"]) == 0, _logs(runs)
    report = json.loads(out.read_text())
    runs_by_name = {r["run"]: r for r in report["runs"]}
    for name in names:
        stopped = runs_by_name[name]["stopped_by"] == "time limit" and runs_by_name[name]["status"] == "partial"
        assert stopped, (runs_by_name[name], _logs(runs))
    assert invocations(runs) == dict.fromkeys(names, 1) and not report["status"]["study_complete"]
    session = report["sessions"][-1]
    assert session["stopped_by"] == "time limit" and session["runs_started"] == 2 and session["workers"] == 2
    a, b = (ledger_of(runs)["runs"][name]["invocations"][0] for name in names)
    assert abs(_started(a) - _started(b)) <= 1  # at once: one after the other, the second starts seconds later

    assert main(argv) == 0, _logs(runs)  # goes on: both finish
    report = json.loads(out.read_text())
    assert report["status"]["study_complete"] and invocations(runs) == dict.fromkeys(names, 2)
    assert report["sessions"][-1]["stopped_by"] is None and report["sessions"][-1]["workers"] == 2
    task = report["tasks"][DOT]
    assert set(task["variants"]) == {"vmbrl3", "scratch"}
    for summary in task["variants"].values():
        assert summary["curve"]["frames"] == [0, 100, 200] and summary["seeds_complete"] == 1
        assert len(summary["curve"]["mean"]) == len(summary["curve"]["ci95_low"]) == 3
    scratch = task["variants"]["scratch"]
    assert task["target"]["score"] == scratch["final_score_mean"] == scratch["per_seed"][0]["final_score"]
    reach = scratch["frames_to_target"]  # 0 where scratch ends no higher than its untrained policy began
    assert reach is not None
    ratio = scratch["sample_efficiency_ratio"]
    assert ratio == pytest.approx(1.0) if reach else ratio is None
    for run in report["runs"]:
        assert run["complete"] and run["steps_done"] == 200 and run["last_exit_code"] == 0, (run, _logs(runs))
        assert run["wall_seconds"] > 0
        assert "OMP_NUM_THREADS=1 python -m vmbrl3_sb3.app.cli train" in run["train_command"]
        assert [(p["threads"], p["invocations"], p["steps"]) for p in run["pace"]] == [(1, 2, 200)]
    logs = {name: (runs / "logs" / f"{name}.log").read_bytes() for name in names}
    assert all(log.count(b"final model:") == 1 and name.encode() in log for name, log in logs.items())
    assert names[1].encode() not in logs[names[0]] and names[0].encode() not in logs[names[1]]  # one log per run

    assert main(argv) == 0  # finished runs are skipped: no new subprocess, no new log lines
    assert invocations(runs) == dict.fromkeys(names, 2)
    assert {name: (runs / "logs" / f"{name}.log").read_bytes() for name in names} == logs
    assert json.loads(out.read_text())["sessions"][-1]["runs_started"] == 0

    # the scratch run alone (--workers 1, never stopped) trains the same as beside another run, stopped and resumed
    alone = tmp_path / "alone"
    assert main(_tiny_argv(alone / "runs", alone / "se.json", tiny_checkpoint, variants=["scratch"])) == 0
    assert ledger_of(alone / "runs")["sessions"][-1]["workers"] == 1
    with np.load(runs / names[1] / "evaluations.npz") as two, np.load(alone / "runs" / names[1] /
                                                                      "evaluations.npz") as one:
        assert list(two["timesteps"]) == list(one["timesteps"]) == [0, 100, 200]  # the untrained policy first
        np.testing.assert_array_equal(two["results"], one["results"])
    final = json.loads((alone / "se.json").read_text())["tasks"][DOT]["variants"]["scratch"]["final_score_mean"]
    assert scratch["final_score_mean"] == final


def test_steal_meter_counts_waited_children_as_ours():
    """A study's training runs are its children: their CPU time is not "other processes" in the session's steal."""
    from benchmarks.common import _own_cpu_seconds

    before = _own_cpu_seconds()
    burn = "import time\nend = time.process_time() + 0.4\nwhile time.process_time() < end: pass"
    subprocess.run([sys.executable, "-c", burn], check=True)
    assert _own_cpu_seconds() - before >= 0.4

