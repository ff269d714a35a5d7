"""benchmarks.study.representation: each pre-trained run's token drift and task-agnostic fit against the checkpoint
it started from, in its folder and in the study's report (and kept by save_runs); none for scratch; a missing
starting checkpoint named."""

import copy
import json
import shutil

import numpy as np
import pytest
import yaml
from study_runs import DOT, ROOT, TINY

from benchmarks.study.representation import (
    HISTORY_KEYS,
    measure,
    reliance_ratio,
    replay_frames,
    replay_windows,
    task_agnostic_reliance,
    tokens_of,
)
from benchmarks.study.representation import main as representation_main
from benchmarks.study.runner import FINISHED
from benchmarks.study.sample_efficiency import main as study_main
from benchmarks.study.save_runs import main as save_main
from benchmarks.study.summary import REPRESENTATION_FILE
from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer
from vmbrl3_sb3.common.checkpoint import load_pretrained

pytestmark = pytest.mark.slow  # a benchmark

RUN = "tests.envs-DotEnv_{}_s0"


def test_each_pretrained_runs_representation_reaches_the_report(tmp_path, tiny_checkpoint, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # tests.envs:DotEnv imports from the repository root
    runs, out = tmp_path / "runs", tmp_path / "se.json"
    argv = ["--tasks", DOT, "--arms", "tuned=vmbrl3", "fixed=vmbrl3:finetune_encoder=false", "naive=naive_finetune",
            "scratch=scratch",
            "--seeds", "0", "--steps", "200", "--eval-freq", "100", "--eval-episodes", "1",
            "--pretrained", str(tiny_checkpoint), "--runs-dir", str(runs), "--out", str(out), *TINY]
    assert study_main(argv) == 0
    assert json.loads(out.read_text())["status"]["study_complete"]

    assert representation_main(["--runs-dir", str(runs)]) == 0
    printed = capsys.readouterr().out
    assert f"{RUN.format('scratch')}: no pre-trained checkpoint, nothing to compare" in printed
    assert not (runs / RUN.format("scratch") / "representation.json").exists()
    tuned, fixed, naive = (json.loads((runs / RUN.format(arm) / "representation.json").read_text())
                           for arm in ("tuned", "fixed", "naive"))
    # The encoder held fixed and the task-agnostic model frozen: the tokens and the fit are the checkpoint's.
    assert fixed["token_drift"] == 0.0 and fixed["task_agnostic_r2"] == fixed["task_agnostic_r2_pretrained"]
    assert tuned["task_agnostic_r2"] != tuned["task_agnostic_r2_pretrained"]  # its tokens moved under the model
    assert tuned["windows"][1] == 50 and 1 < tuned["windows"][0] <= 64  # windows inside its 4 short episodes
    assert tuned["complete"] and tuned["model"] == "final_model.zip" and tuned["num_timesteps"] == 200
    # No stack: the checkpoint's fit to the run's frames, and none at the end (its one model is no task-agnostic one).
    assert naive["task_agnostic_r2"] is None and isinstance(naive["task_agnostic_r2_pretrained"], float)
    assert naive["task_agnostic_reliance"] is None and naive["posterior_losses"] is None
    assert naive["token_drift"] > 1e-4

    # The same number by hand: the final model's tokens of the replay's frames against the checkpoint's encoder's.
    run_dir = runs / RUN.format("tuned")
    model = VMBRL3.load(run_dir / "final_model.zip", device="cpu")
    frames = replay_frames(SequenceReplayBuffer.load(run_dir / tuned["frames_from"], device="cpu"), 512)
    assert len(frames) == tuned["frames"] > 100 and frames.dtype == np.uint8
    reference = copy.deepcopy(model.policy.encoder)
    reference.load_state_dict(load_pretrained(tiny_checkpoint).encoder)
    tokens, tokens_0 = tokens_of(model.policy.encoder, frames).numpy(), tokens_of(reference, frames).numpy()
    assert tuned["token_drift"] == pytest.approx(np.linalg.norm(tokens - tokens_0) / np.linalg.norm(tokens_0),
                                                 rel=1e-5)
    assert tuned["token_drift"] > 1e-4  # the fine-tuned encoder moved

    # The mean ablations change what the posterior sees (each loss moves), and leave the model as it was.
    buffer = SequenceReplayBuffer.load(run_dir / tuned["frames_from"], device="cpu")
    batch = replay_windows(buffer)
    tokens = tokens_of(model.policy.encoder, batch.obs.numpy())
    first = task_agnostic_reliance(model.policy.world_model, tokens, batch)
    assert first == task_agnostic_reliance(model.policy.world_model, tokens, batch)  # restored, and seeded
    losses = first["losses"]
    assert losses == tuned["posterior_losses"] and first["task_agnostic_reliance"] == tuned["task_agnostic_reliance"]
    for part in ("task_agnostic_mean", "embedding_mean"):
        assert losses[part]["rep_loss"] != losses["trained"]["rep_loss"], part
    assert tuned["task_agnostic_reliance"] == reliance_ratio(losses)

    assert study_main([*argv, "--aggregate-only"]) == 0
    variants = json.loads(out.read_text())["tasks"][DOT]["variants"]
    for arm, record in (("tuned", tuned), ("fixed", fixed)):
        for key in ("token_drift", "task_agnostic_r2_pretrained", "task_agnostic_r2", "task_agnostic_reliance"):
            if record[key] is None:
                assert key not in variants[arm]["final_train"], (arm, key)
            else:
                assert variants[arm]["final_train"][key] == pytest.approx(record[key]), (arm, key)
    assert not {"token_drift", "task_agnostic_r2"} & set(variants["scratch"]["final_train"])
    assert "task_agnostic_r2" not in variants["naive"]["final_train"]
    assert variants["naive"]["final_train"]["token_drift"] == pytest.approx(naive["token_drift"])
    assert "reward_loss" in variants["tuned"]["final_train"]  # beside the logged metrics

    # A rerun skips what is up to date; one at a newer model keeps the earlier steps' figures in its history.
    assert representation_main(["--runs-dir", str(runs)]) == 0
    assert f"{RUN.format('tuned')}: up to date" in capsys.readouterr().out
    assert json.loads((run_dir / "representation.json").read_text()) == tuned
    assert tuned["history"] == [{k: tuned[k] for k in HISTORY_KEYS}]
    earlier = {**tuned, "complete": False, "num_timesteps": 100, "token_drift": 0.5}
    (run_dir / "representation.json").write_text(json.dumps({**earlier, "history": [
        {k: earlier[k] for k in HISTORY_KEYS}]}))
    assert representation_main(["--runs-dir", str(runs)]) == 0
    again = json.loads((run_dir / "representation.json").read_text())
    steps = [(e["num_timesteps"], e["token_drift"]) for e in again["history"]]
    assert steps == [(100, 0.5), (200, tuned["token_drift"])]
    assert again["token_drift"] == tuned["token_drift"] and again["complete"]

    saved = tmp_path / "saved"
    assert save_main(["--runs-dir", str(runs), "--to", str(saved)]) == 0
    kept = saved / RUN.format("tuned") / "representation.json"
    assert kept.read_bytes() == (run_dir / "representation.json").read_bytes()


def test_a_run_whose_starting_checkpoint_is_gone_is_named(tmp_path, tiny_checkpoint, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    ckpt = tmp_path / "moved.safetensors"
    shutil.copy(tiny_checkpoint, ckpt)
    runs = tmp_path / "runs"
    assert study_main(["--tasks", DOT, "--variants", "vmbrl3", "--target", "vmbrl3", "--seeds", "0", "--steps",
                       "100", "--eval-freq", "100", "--eval-episodes", "1", "--pretrained", str(ckpt),
                       "--runs-dir", str(runs), "--out", str(tmp_path / "se.json"), *TINY]) == 0
    config = yaml.safe_load((runs / RUN.format("vmbrl3") / "config.yml").read_text())
    assert config["pretrained"]["path"] == str(ckpt.resolve())
    ckpt.write_bytes(b"other bytes")  # the recorded file no longer has the recorded digest

    assert representation_main(["--runs-dir", str(runs)]) == 1
    err = capsys.readouterr().err
    assert f"{RUN.format('vmbrl3')} started from" in err and f"put that file back at {ckpt.resolve()}" in err
    assert not (runs / RUN.format("vmbrl3") / "representation.json").exists()


def test_the_reliance_is_the_ratio_of_the_two_ablations_costs():
    losses = {"trained": {"rep_loss": 7.0, "reward_loss": 0.5},
              "task_agnostic_mean": {"rep_loss": 8.0, "reward_loss": 0.5},
              "embedding_mean": {"rep_loss": 11.0, "reward_loss": 1.5}}
    assert reliance_ratio(losses) == pytest.approx(1.0 / 5.0)
    assert reliance_ratio({**losses, "embedding_mean": {"rep_loss": 6.0, "reward_loss": 0.5}}) is None  # no yardstick
    assert reliance_ratio({k: v for k, v in losses.items() if k != "embedding_mean"}) is None  # no concat_embed


def test_a_run_finished_on_another_machine_keeps_its_representation(tmp_path):
    """restore_runs brings a finished run back as its curves, files and finished.json, without checkpoints: its
    representation.json of the final model is up to date; without one, the error says where to measure it."""
    run = tmp_path / "DMC-cheetah-run_vmbrl3_s0"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.yml").write_text(yaml.safe_dump({"env": "DMC-cheetah-run", "pretrained": {"name": "x"}}))
    (run / FINISHED).write_text(json.dumps({"num_timesteps": 100}))
    with pytest.raises(FileNotFoundError, match="finished on another machine .* measure it where its checkpoints are"):
        measure(run, 64)
    (run / REPRESENTATION_FILE).write_text(json.dumps({"complete": True, "num_timesteps": 100}))
    assert measure(run, 64) == f"{run.name}: up to date"
    (run / FINISHED).unlink()  # neither finished here nor elsewhere: no checkpoint yet
    with pytest.raises(FileNotFoundError, match="no complete checkpoint yet"):
        measure(run, 64)
