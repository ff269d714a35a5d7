"""Bad input, one test per row of the README's "Bad input" table: each error names the problem and the fix."""

import errno
import json
import os
import shutil
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from envs import DotEnv
from gymnasium import spaces
from tiny_train import TINY_TRAIN

from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.common.io import atomic_save_npz
from vmbrl3_sb3.common.zoo import ZOO_DIR, sha256_of

ROOT = Path(__file__).resolve().parent.parent
DOT = "tests.envs:DotEnv"
RUN = "tests.envs-DotEnv_scratch_s0"  # --pretrained none: a scratch run
TINY = [*TINY_TRAIN, "--no-progress", "--eval-freq", "0"]


class BigDot(DotEnv):
    """96x96 frames: a model or checkpoint of 64x64 ones does not fit."""

    def __init__(self) -> None:
        super().__init__(size=96)


class DiscreteDot(DotEnv):
    """DotEnv with a discrete action space."""

    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Discrete(3)


class StateEnv(gym.Env):
    """A vector-observation env."""

    observation_space = spaces.Box(-1, 1, (4,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)


class NanDot(DotEnv):
    """DotEnv whose 130th step (over all episodes) returns a NaN reward."""

    steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        NanDot.steps += 1
        return obs, float("nan") if NanDot.steps == 130 else reward, terminated, truncated, info


@pytest.fixture(autouse=True)
def _in_repo(monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.syspath_prepend(str(ROOT))


@pytest.fixture
def zoo(tmp_path, monkeypatch, tiny_checkpoint):
    """A zoo with a good, a missing and a corrupted (sha mismatch) tiny checkpoint."""
    folder = tmp_path / "zoo"
    (folder / "pretrained").mkdir(parents=True)
    shutil.copy(ZOO_DIR / "vmbrl3.yml", folder / "vmbrl3.yml")
    shutil.copy(tiny_checkpoint, folder / "pretrained" / "tiny.safetensors")
    build = ["vmbrl3 collect metaworld --out data/mw", "vmbrl3 pretrain --data data/mw --out tiny.safetensors"]
    entries = {"tiny-ok": {"file": "tiny.safetensors", "sha256": sha256_of(tiny_checkpoint), "size": "tiny"},
               "tiny-missing": {"file": "nowhere.safetensors", "size": "tiny", "commands": build},
               "tiny-bad-sha": {"file": "tiny.safetensors", "sha256": "0" * 64, "size": "tiny", "commands": build}}
    (folder / "pretrained.yml").write_text(yaml.safe_dump(entries))
    monkeypatch.setenv("VMBRL3_ZOO", str(folder))
    monkeypatch.setenv("VMBRL3_HOME", str(tmp_path / "home"))
    return folder


def _error(capsys, argv, problem, fix, first_line=True):
    """Run ``vmbrl3 ARGV``: exit 2, one ``vmbrl3: error:`` message naming the problem and the fix."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    message = err[err.index("vmbrl3: error: "):]
    assert "Traceback" not in err, err
    line = message.splitlines()[0]
    assert problem in line, message
    assert fix in (line if first_line else message), message
    return message


def _train(tmp_path, *args):
    return ["train", *TINY, "--log-dir", str(tmp_path / "runs"), *args]


def test_unknown_env_id(capsys, tmp_path):
    _error(capsys, _train(tmp_path, "--env", "DMC-chetah-run"), "Unknown env id 'DMC-chetah-run'",
           "Did you mean: DMC-cheetah-run")
    _error(capsys, _train(tmp_path, "--env", "tests.envs:NoSuchEnv"), "has no 'NoSuchEnv'", "tests.envs")
    assert not any((tmp_path / "runs").glob("*"))  # no run folder left behind


def test_image_env_of_another_size_than_the_checkpoint(capsys, tmp_path, tiny_checkpoint):
    argv = _train(tmp_path, "--env", "test_bad_input:BigDot", "--pretrained", str(tiny_checkpoint))
    _error(capsys, argv, "image_size: checkpoint 64 vs agent 96", "use a checkpoint pre-trained for these")
    assert not any((tmp_path / "runs").glob("*"))  # no run folder left behind


def test_discrete_action_space(capsys, tmp_path):
    _error(capsys, _train(tmp_path, "--env", "test_bad_input:DiscreteDot", "--pretrained", "none"),
           "needs a continuous (Box) action space, got Discrete(3)", "an algorithm for discrete actions")


def test_non_image_observation_space(capsys, tmp_path):
    _error(capsys, _train(tmp_path, "--env", "test_bad_input:StateEnv", "--pretrained", "none"),
           "it needs uint8 RGB image observations (H, W, 3), got Box(-1.0, 1.0, (4,), float32)",
           "wrap yours, e.g. gymnasium.wrappers.AddRenderObservation")
    _error(capsys, _train(tmp_path, "--env", "tests.envs:DotEnv", "--pretrained", "none", "-p", "buffer_size=1"),
           "buffer_size=1 leaves fewer than 2 frames", "buffer_size")


def test_total_timesteps_not_positive(capsys, tmp_path):
    from vmbrl3_sb3 import VMBRL3

    for steps in ("0", "-5"):
        _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "--steps", steps),
               f"--steps must be a positive number, got {steps}", "pass e.g. --steps 100000")
    model = VMBRL3(DotEnv(), size="tiny", buffer_size=1000)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match=r"total_timesteps must be a positive integer, got"):
            model.learn(bad)


def test_pretrained_unknown_missing_sha_mismatch_preset_mismatch(capsys, tmp_path, zoo):
    base = _train(tmp_path, "--env", DOT)
    _error(capsys, [*base, "--pretrained", "tiny-okk"], "unknown pre-trained checkpoint 'tiny-okk'",
           "Pass a registry name or a path to a .safetensors file")
    _error(capsys, [*base, "--pretrained", str(tmp_path / "gone.safetensors")], "gone.safetensors does not exist",
           "give an existing .safetensors file, a zoo name (vmbrl3 zoo list) or --pretrained none")
    _error(capsys, [*base, "--pretrained", "tiny-missing"], "pre-trained checkpoint 'tiny-missing'",
           "vmbrl3 pretrain --data data/mw --out tiny.safetensors", first_line=False)
    _error(capsys, [*base, "--pretrained", "tiny-bad-sha"], "but the registry says 0000",
           "Delete the file and rebuild it with", )
    _error(capsys, [*base, "--size", "small", "--pretrained", "tiny-ok"], "size: checkpoint 'tiny' vs agent 'small'",
           "Create the agent with the checkpoint's settings")
    assert not any((tmp_path / "runs").glob("*"))  # no run folder left behind


def _pretrain(data, tmp_path, *args):
    return ["pretrain", "--data", str(data), "--out", str(tmp_path / "out.safetensors"), "--size", "tiny",
            "--steps", "1", "--log-dir", str(tmp_path / "logs"), *args]


def test_empty_missing_or_unreadable_video_folder(capsys, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    _error(capsys, _pretrain(empty, tmp_path), f"in {empty}", "make some with: vmbrl3 collect")
    _error(capsys, _pretrain(tmp_path / "nope", tmp_path), "does not exist", "make one with: vmbrl3 collect")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.mp4").write_bytes(b"not a video")
    (broken / "b.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.warns(UserWarning, match="a.mp4"):
        _error(capsys, _pretrain(broken, tmp_path), f"no usable videos (.npz, .mp4, .avi, .webm) in {broken}",
               "make some with: vmbrl3 collect")
    assert not (tmp_path / "out.safetensors").exists()


def test_video_shorter_than_the_sequence_length(capsys, tmp_path):
    data = tmp_path / "short"
    atomic_save_npz(data / "a.npz", frames=np.zeros((6, 64, 64, 3), np.uint8))
    with pytest.warns(UserWarning, match="shorter than seq_len=8: .*a.npz"):
        _error(capsys, _pretrain(data, tmp_path, "--seq-len", "8"), "no video in", "use a shorter --seq-len")


def test_hyperparameter_override_unknown_key_or_wrong_type(capsys, tmp_path):
    base = _train(tmp_path, "--env", DOT)
    _error(capsys, [*base, "-p", "lerning_rate=1e-3"], "-p lerning_rate: unknown hyperparameter",
           "nearest valid keys: learning_rate")
    _error(capsys, [*base, "-p", "batch_size=abc"], "-p batch_size: expected int, got str 'abc'", "expected int")
    _error(capsys, [*base, "-p", "batch_size"], "-p 'batch_size': expected key=value", "e.g. -p learning_rate=1e-4")
    _error(capsys, [*base, "-p", "seed=3"], "-p seed: set by --seed", "--seed")


def test_env_kwargs_not_key_value_or_not_taken(capsys, tmp_path):
    base = _train(tmp_path, "--env", DOT, "--pretrained", "none")
    _error(capsys, [*base, "--env-kwargs", "episode_length"], "--env-kwargs 'episode_length': expected KEY:VALUE",
           "e.g. --env-kwargs size:84")
    _error(capsys, [*base, "--env-kwargs", "colour:red"], f"--env-kwargs {{'colour': 'red'}}: {DOT} does not take them",
           "pass only arguments of the env")
    assert not (tmp_path / "runs").exists()


def test_several_envs_with_a_non_vectorisable_env(capsys, tmp_path, monkeypatch):
    def workers_die(factories):
        raise EOFError

    monkeypatch.setattr("vmbrl3_sb3.app.envs.SubprocVecEnv", workers_die)
    _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "--n-envs", "2"),
           f"--n-envs 2: {DOT} cannot be vectorised", "run with --n-envs 1")
    _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "--n-envs", "0"),
           "--n-envs must be at least 1, got 0", "at least 1")


def test_non_finite_reward_stops_with_the_checkpoint_intact(capsys, tmp_path):
    NanDot.steps = 0
    argv = _train(tmp_path, "--env", "test_bad_input:NanDot", "--pretrained", "none", "--steps", "200",
                  "--checkpoint-freq", "100")
    _error(capsys, argv, "the environment returned a non-finite reward [nan] at step 130", "fix the env's reward")
    run = tmp_path / "runs" / "test_bad_input-NanDot_scratch_s0"
    latest = json.loads((run / "checkpoints" / "latest.json").read_text())
    assert latest["num_timesteps"] == 100
    with zipfile.ZipFile(run / "checkpoints" / latest["dir"] / "model.zip") as zf:
        assert zf.testzip() is None
    from vmbrl3_sb3 import VMBRL3

    model = VMBRL3.load(run / "checkpoints" / latest["dir"] / "model.zip")
    assert all(np.isfinite(p.detach().numpy()).all() for p in model.policy.parameters())

    # the same run folder: a model for 64x64 frames evaluated on a 96x96 env
    _error(capsys, ["eval", "--model", str(run), "--env", "test_bad_input:BigDot"],
           "was trained on 64x64 observations, but test_bad_input:BigDot gives 96x96",
           "use the env (and frame size) it was trained on")


def test_disk_full_while_saving_keeps_the_previous_checkpoint(capsys, tmp_path, monkeypatch):
    import vmbrl3_sb3.common.io

    real_replace = os.replace

    def replace(src, dst):
        if "step_000000100" in str(dst):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(vmbrl3_sb3.common.io.os, "replace", replace)
    argv = _train(tmp_path, "--env", DOT, "--pretrained", "none", "--steps", "150", "--checkpoint-freq", "50")
    run = tmp_path / "runs" / RUN
    message = _error(capsys, argv, f"disk full while writing checkpoint {run / 'checkpoints' / 'step_000000100'}",
                     "continues from it")
    assert "(step 50, " in message and f"vmbrl3 train --resume {run}" in message and "free space" in message
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["num_timesteps"] == 50
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest.json", "step_000000050"]
    with zipfile.ZipFile(run / "checkpoints" / "step_000000050" / "model.zip") as zf:
        assert zf.testzip() is None
    monkeypatch.setattr(vmbrl3_sb3.common.io.os, "replace", real_replace)
    assert main(["train", "--resume", str(run), "--env", DOT, "--no-progress"]) == 0
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["num_timesteps"] == 150


def test_disk_full_anywhere_else_is_one_line(capsys, tmp_path, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "runs" / RUN / "config.yml"))

    monkeypatch.setattr("vmbrl3_sb3.app.run.Run.write_config", full)
    _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "--steps", "10"),
           f"disk full while writing {tmp_path / 'runs' / RUN / 'config.yml'}", "free space, then start the run again")


# -- round 2 (issue 17) -------------------------------------------------------------------------------------------


class InfDot(DotEnv):
    """DotEnv whose action space has no bounds."""

    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)


class StepRaises(DotEnv):
    """DotEnv whose 130th step (over all episodes) raises."""

    steps = 0

    def step(self, action):
        StepRaises.steps += 1
        if StepRaises.steps == 130:
            raise RuntimeError("the simulator diverged")
        return super().step(action)


def test_a_nan_frame_is_refused_and_a_reset_clears_a_poisoned_state():
    from vmbrl3_sb3 import VMBRL3

    model = VMBRL3(DotEnv(), size="tiny", buffer_size=1000, seed=0)
    clean = np.transpose(DotEnv().reset(seed=0)[0], (2, 0, 1))
    start = np.array([True])
    expected, state = model.predict(clean, None, start, deterministic=True)
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match=r"the observation holds 12288 NaN/inf value\(s\).*uint8 frames"):
            model.predict(np.full(clean.shape, bad, np.float32), state, np.array([False]), deterministic=True)
    poisoned = tuple(np.full_like(part, np.nan) for part in state)  # e.g. from a caller's own NaN
    action, fresh = model.predict(clean, poisoned, start, deterministic=True)
    assert all(np.isfinite(part).all() for part in fresh)
    np.testing.assert_array_equal(action, expected)


def test_settings_no_update_can_run_with(capsys, tmp_path):
    for key in ("train_freq", "imagination_horizon", "batch_size"):
        _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "-p", f"{key}=0"),
               f"{key}=0: must be an integer >= 1", f"-p {key}=")
    _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "-p", "gamma=2"),
           "gamma=2.0: must be a number in (0, 1]", "-p gamma=0.99")
    assert not any((tmp_path / "runs").glob("*"))  # found before the run: no folder that can be neither rerun
    # nor resumed


def test_action_space_with_infinite_bounds(capsys, tmp_path):
    _error(capsys, _train(tmp_path, "--env", "test_bad_input:InfDot", "--pretrained", "none"),
           "VMBRL3 needs a bounded action space", "RescaleAction")


def test_replay_buffer_larger_than_memory_and_the_image_size_before_it(capsys, tmp_path, tiny_checkpoint):
    huge = ["-p", "buffer_size=1000000000"]
    _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", *huge),
           "buffer_size=1000000000 frames of 3x64x64 need", "lower buffer_size, e.g. -p buffer_size=")
    _error(capsys, _train(tmp_path, "--env", "test_bad_input:BigDot", "--pretrained", str(tiny_checkpoint), *huge),
           "image_size: checkpoint 64 vs agent 96", "use a checkpoint pre-trained for these")


@pytest.mark.parametrize("command", ["train", "eval", "pretrain"])
def test_device_unknown_or_absent(capsys, tmp_path, command):
    base = {"train": _train(tmp_path, "--env", DOT, "--pretrained", "none"),
            "eval": ["eval", "--model", str(tmp_path / "agent.zip"), "--env", DOT],
            "pretrain": _pretrain(tmp_path, tmp_path)}[command]
    if command == "eval":
        from vmbrl3_sb3 import VMBRL3

        VMBRL3(DotEnv(), size="tiny", buffer_size=1000).save(tmp_path / "agent.zip")
    _error(capsys, [*base, "--device", "bogus"], "--device 'bogus' is not a torch device", "use auto, cpu, cuda")
    if not torch.cuda.is_available():  # SB3 alone would run on the CPU silently
        _error(capsys, [*base, "--device", "cuda"], "--device 'cuda': no CUDA GPU is visible", "use --device cpu")


def test_corrupt_run_config(capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yml").write_text("format: vmbrl3-run-1\nenv: [unclosed\n")
    from vmbrl3_sb3 import VMBRL3

    VMBRL3(DotEnv(), size="tiny", buffer_size=1000).save(run / "final_model.zip")
    for argv in (["train", "--resume", str(run)], ["eval", "--model", str(run)]):
        _error(capsys, argv, f"{run / 'config.yml'} is not valid YAML", "restore it")


def test_pretrained_checkpoint_without_config(capsys, tmp_path):
    from safetensors.torch import save_file

    from vmbrl3_sb3.common.checkpoint import FORMAT

    path = tmp_path / "bare.safetensors"
    save_file({"encoder.w": torch.zeros(2)}, str(path), metadata={"format": FORMAT})
    _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", str(path)),
           f"{path} has no readable 'config' in its metadata", "rebuild it with vmbrl3 pretrain")


def test_env_raising_in_step_is_one_line_and_keeps_the_checkpoint(capsys, tmp_path):
    StepRaises.steps = 0
    argv = _train(tmp_path, "--env", "test_bad_input:StepRaises", "--pretrained", "none", "--steps", "200",
                  "--checkpoint-freq", "100")
    message = _error(capsys, argv, "the env test_bad_input:StepRaises raised RuntimeError: the simulator diverged",
                     "fix the env")
    run = tmp_path / "runs" / "test_bad_input-StepRaises_scratch_s0"
    assert "test_bad_input.py" in message and f"vmbrl3 train --resume {run} --env test_bad_input:StepRaises" in message
    assert json.loads((run / "checkpoints" / "latest.json").read_text())["num_timesteps"] == 100


@pytest.fixture
def read_only(tmp_path):
    """A folder nothing can be written into: immutable (``chattr +i``, which holds for root too) or mode 0o555."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    immutable = shutil.which("chattr") is not None and os.system(f"chattr +i '{folder}' 2>/dev/null") == 0
    if not immutable:
        folder.chmod(0o555)
    try:
        (folder / "probe").write_text("")
    except OSError:
        pass
    else:
        pytest.skip("cannot make a folder read-only here")
    yield folder
    if immutable:
        os.system(f"chattr -i '{folder}'")
    folder.chmod(0o755)


@pytest.fixture
def agent_zip(tmp_path):
    from vmbrl3_sb3 import VMBRL3

    path = tmp_path / "agent.zip"
    VMBRL3(DotEnv(), size="tiny", buffer_size=1000).save(path)
    return path


def test_read_only_output_folder_is_found_before_the_work(capsys, tmp_path, read_only, agent_zip, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("the work ran before the output folder was checked")

    monkeypatch.setattr("vmbrl3_sb3.app.evaluation.evaluate", no_work)
    monkeypatch.setattr("vmbrl3_sb3.app.imagine.imagination_strip", no_work)
    monkeypatch.setattr("vmbrl3_sb3.pretraining.pretrain.Pretrainer._run_phase", no_work)
    monkeypatch.setattr("vmbrl3_sb3.pretraining.collect.collect_dmc", no_work)
    eval_ = ["eval", "--model", str(agent_zip), "--env", DOT]
    for argv, flag in [([*eval_, "--json", str(read_only / "r.json")], "--json"),
                       ([*eval_, "--video", str(read_only / "r.mp4")], "--video"),
                       (["imagine", "--model", str(agent_zip), "--env", DOT, "--out", str(read_only / "s.png")],
                        "--out"),
                       (_pretrain(ROOT / "tests", tmp_path)[:4] + [str(read_only / "o.safetensors")]
                        + _pretrain(ROOT / "tests", tmp_path)[5:], "--out"),
                       (["collect", "dmc", "--out", str(read_only / "videos"), "--tasks", "cheetah-run"], "--out"),
                       (["plot", str(tmp_path), "--out", str(read_only / "p.png")], "--out")]:
        _error(capsys, argv, f"{flag} {read_only}", "pass a writable place")
    _error(capsys, ["train", *TINY, "--env", DOT, "--pretrained", "none", "--log-dir", str(read_only / "runs")],
           f"cannot write the run folder {read_only / 'runs' / RUN}", "pass a writable --log-dir")


def test_disk_full_on_a_run_without_checkpoints_names_the_file_and_no_resume(capsys, tmp_path, monkeypatch):
    import vmbrl3_sb3.common.io

    real_replace = os.replace

    def replace(src, dst):
        if str(dst).endswith("final_model.zip"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as a full disk's write gives it: no file name
        return real_replace(src, dst)

    monkeypatch.setattr(vmbrl3_sb3.common.io.os, "replace", replace)
    run = tmp_path / "runs" / RUN
    line = _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "--steps", "20",
                                 "--checkpoint-freq", "0"), f"disk full while writing {run / 'final_model.zip'}",
                  "start the run again: it has no checkpoint to resume from")
    assert "--resume" not in line
    line = _error(capsys, _train(tmp_path, "--env", DOT, "--pretrained", "none", "--steps", "120", "--seed", "1",
                                 "--checkpoint-freq", "100"), "disk full while writing",
                  "--resume")
    assert "continues from step" in line
