"""The ``vmbrl3`` command end to end on tiny settings, in-process, with DotEnv (tests/envs.py, no MuJoCo)."""

import csv
import functools
import json
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import torch
import yaml
from envs import DotEnv
from tiny_train import TINY_TRAIN

from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.common.images import HEADER_HEIGHT, LABEL_WIDTH, MARK
from vmbrl3_sb3.common.zoo import ZOO_DIR, sha256_of

DOT = "tests.envs:DotEnv"
RUN = "tests.envs-DotEnv_vmbrl3_s0"
TINY = [*TINY_TRAIN, "--no-progress"]
SCHEDULE = ["--eval-freq", "50", "--eval-episodes", "1", "--checkpoint-freq", "100"]


class BigDotEnv(DotEnv):
    """DotEnv with 96x96 frames: a model trained on 64x64 ones does not fit it."""

    def __init__(self) -> None:
        super().__init__(size=96)


@pytest.fixture(scope="module")
def zoo(tmp_path_factory, tiny_checkpoint):
    """A zoo folder ($VMBRL3_ZOO) with one present checkpoint (tiny-test) and one missing one."""
    folder = tmp_path_factory.mktemp("zoo")
    shutil.copy(ZOO_DIR / "vmbrl3.yml", folder / "vmbrl3.yml")
    (folder / "pretrained").mkdir()
    shutil.copy(tiny_checkpoint, folder / "pretrained" / "tiny-test.safetensors")
    registry = {
        "tiny-test": {"file": "tiny-test.safetensors", "sha256": sha256_of(tiny_checkpoint), "size": "tiny",
                      "description": "random tiny weights for tests", "commands": ["vmbrl3 pretrain --size tiny"]},
        "absent-small": {"file": "absent-small.safetensors", "size": "small", "description": "never built",
                         "commands": ["vmbrl3 collect metaworld --out data/mw",
                                      "vmbrl3 pretrain --data data/mw --out absent-small.safetensors"]},
    }
    (folder / "pretrained.yml").write_text(yaml.safe_dump(registry))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VMBRL3_ZOO", str(folder))
        mp.setenv("VMBRL3_HOME", str(folder / "home"))
        yield folder


@pytest.fixture(scope="module")
def run(zoo, tmp_path_factory):
    """A finished 150-step run: evaluations at 50, 100, 150, a checkpoint at 100 then the final one at 150."""
    log_dir = tmp_path_factory.mktemp("runs")
    args = ["train", "--env", DOT, "--pretrained", "tiny-test", *TINY, *SCHEDULE, "--steps", "150"]
    assert main([*args, "--log-dir", str(log_dir)]) == 0
    return log_dir / RUN


def _error(capsys, argv, match):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("vmbrl3: error: ") and "Traceback" not in err, err
    assert match in err.splitlines()[0], err
    return err


def _timesteps(path):
    with np.load(path) as data:
        return data["timesteps"].tolist()


# ---------------------------------------------------------------------------------------------- train


def test_train_writes_the_run_folder(run, zoo):
    from vmbrl3_sb3 import VMBRL3

    config = yaml.safe_load((run / "config.yml").read_text())
    assert config["env"] == DOT and config["variant"] == "vmbrl3" and config["seed"] == 0
    assert config["action_repeat"] == 1 and config["observation_shape"] == [64, 64, 3]
    pretrained = Path(config["pretrained"]["path"])
    assert pretrained == zoo / "pretrained" / "tiny-test.safetensors"
    assert config["pretrained"]["sha256"] == sha256_of(pretrained)
    agent = config["agent"]
    assert agent["size"] == "tiny" and agent["batch_size"] == 4 and agent["learning_starts"] == 100
    assert agent["gamma"] == 0.99 and agent["imagination_horizon"] == 15  # zoo and constructor defaults recorded
    assert config["settings"]["hyperparams"]["batch_length"] == 16

    with np.load(run / "evaluations.npz") as evaluations:
        assert evaluations["timesteps"].tolist() == [0, 50, 100, 150]  # the untrained policy first
        assert evaluations["results"].shape == evaluations["ep_lengths"].shape == (4, 1)
        assert (evaluations["ep_lengths"] == 50).all()
    rows = list(csv.DictReader((run / "progress.csv").open()))
    assert rows and {"eval/mean_reward", "time/total_timesteps"} <= set(rows[0])
    assert list(run.glob("events.out.tfevents.*"))
    strip = matplotlib.image.imread(run / "imagination.png")  # truth / model / error rows of 5 + 15 frames
    assert strip.shape == (HEADER_HEIGHT + 3 * 66 + 2, LABEL_WIDTH + 20 * 66 + 2, 3)

    latest = json.loads((run / "checkpoints" / "latest.json").read_text())
    assert latest["num_timesteps"] == 150
    folder = run / "checkpoints" / latest["dir"]
    assert sorted(p.name for p in folder.iterdir()) == ["model.zip", "replay.npz", "state.json"]
    assert sorted(p.name for p in (run / "checkpoints").glob("step_*")) == ["step_000000100", latest["dir"]]  # the
    # one before the newest is kept (a fallback), older ones are pruned
    state = json.loads((folder / "state.json").read_text())
    assert state["num_timesteps"] == 150 and {"torch", "numpy", "python", "action_space"} <= set(state["rng"])
    assert state["evaluation"]["timesteps"] == [0, 50, 100, 150] and state["logger"]["csv_rows"] == len(rows)

    model = VMBRL3.load(run / "final_model.zip")
    assert model.num_timesteps == 150 and model._n_updates > 0
    with np.load(run / "evaluations.npz") as evaluations:  # saved at each "New best mean reward!": the first max
        best_step = int(evaluations["timesteps"][np.argmax(evaluations["results"].mean(1))])
    assert VMBRL3.load(run / "best_model.zip").num_timesteps == best_step


def test_resume_continues_the_step_counter(run, tmp_path):
    from vmbrl3_sb3 import VMBRL3

    log_dir = tmp_path / "runs"
    shutil.copytree(run.parent, log_dir)
    resumed = log_dir / RUN
    before = VMBRL3.load(resumed / "final_model.zip")
    half_written = resumed / "checkpoints" / "step_000000999"  # a killed write: never named by latest.json
    half_written.mkdir()
    (half_written / "model.zip").write_bytes(b"partial")
    args = ["train", "--env", DOT, "--pretrained", "tiny-test", *TINY, *SCHEDULE, "--log-dir", str(log_dir)]
    assert main([*args, "--resume", "--steps", "200"]) == 0

    model = VMBRL3.load(resumed / "final_model.zip")
    assert model.num_timesteps == 200 and model._n_updates > before._n_updates
    assert _timesteps(resumed / "evaluations.npz") == [0, 50, 100, 150, 200]  # no second step-0 evaluation on resume
    config = yaml.safe_load((resumed / "config.yml").read_text())
    assert config["resumed"][0]["from"] == 150 and config["settings"]["steps"] == 200
    steps = [int(r["time/total_timesteps"]) for r in csv.DictReader((resumed / "progress.csv").open())]
    assert steps == sorted(steps) and steps[-1] == 200
    assert sorted(p.name for p in (resumed / "checkpoints").glob("step_*")) == ["step_000000150", "step_000000200"]

    twin = tmp_path / "twin"  # resuming the same checkpoint again (by its folder) gives the same agent
    shutil.copytree(run, twin)
    assert main(["train", "--resume", str(twin), "--env", DOT, "--steps", "200", "--no-progress"]) == 0
    state, twin_state = model.policy.state_dict(), VMBRL3.load(twin / "final_model.zip").policy.state_dict()
    assert all(torch.equal(value, twin_state[key]) for key, value in state.items() if torch.is_tensor(value))


def test_resume_of_a_run_folder_refuses_other_settings(run, capsys):
    _error(capsys, ["train", "--resume", str(run), "--seed", "3"], "started with --seed 0, not 3")
    _error(capsys, ["train", "--resume", str(run), "--env-kwargs", "episode_length:30"],
           "started with --env-kwargs {}, not {'episode_length': 30}")


def test_another_run_of_the_same_flags_gets_a_numbered_folder(run, tmp_path, capsys):
    log_dir = tmp_path / "runs"
    shutil.copytree(run, log_dir / RUN)
    args = ["train", "--env", DOT, "--pretrained", "tiny-test", *TINY, "--steps", "10", "--eval-freq", "0",
            "--checkpoint-freq", "0", "--log-dir", str(log_dir)]
    assert main(args) == 0 and main(args) == 0
    assert f"{log_dir / RUN} exists: this run goes to {log_dir / (RUN + '_3')}" in capsys.readouterr().err
    assert sorted(p.name for p in log_dir.iterdir()) == [RUN, f"{RUN}_2", f"{RUN}_3"]
    assert yaml.safe_load((log_dir / f"{RUN}_3" / "config.yml").read_text())["settings"]["steps"] == 10
    same = ["train", "--env", DOT, "--pretrained", "tiny-test", *TINY, *SCHEDULE, "--log-dir", str(log_dir)]
    assert main([*same, "--resume", "--steps", "150"]) == 0  # --resume still means the flags' own folder
    assert "has already run 150 of 150 steps" in capsys.readouterr().err
    assert len(list(log_dir.iterdir())) == 3


def test_train_merges_the_zoo_once_and_resolves_the_checkpoint_once(zoo, tmp_path, monkeypatch):
    """One ``agent_arguments`` (it names the run folder and builds the agent), one resolution of the zoo name (the
    agent gets its file): counted, and the merged arguments are the ones the agent and config.yml got."""
    from vmbrl3_sb3.agent import vmbrl3 as agent_module
    from vmbrl3_sb3.app import training
    from vmbrl3_sb3.common import zoo as zoo_module

    merges, resolved, built = [], [], []
    merge, resolve = training.agent_arguments, zoo_module.resolve_pretrained

    def counted_merge(env_id, settings):
        merges.append(merge(env_id, settings))
        return merges[-1]

    def counted_resolve(name):
        resolved.append(str(name))
        return resolve(name)

    original_init = agent_module.VMBRL3.__init__

    @functools.wraps(original_init)  # the signature stays the agent's: -p checks against it
    def built_with(self, *args, **kwargs):
        built.append(kwargs)
        original_init(self, *args, **kwargs)

    monkeypatch.setattr(training, "agent_arguments", counted_merge)
    monkeypatch.setattr(zoo_module, "resolve_pretrained", counted_resolve)
    monkeypatch.setattr(agent_module, "resolve_pretrained", counted_resolve)
    monkeypatch.setattr(agent_module.VMBRL3, "__init__", built_with)
    args = ["train", "--env", DOT, "--pretrained", "tiny-test", *TINY, "-p", "gamma=0.9", "--steps", "10",
            "--eval-freq", "0", "--checkpoint-freq", "0", "--log-dir", str(tmp_path)]
    assert main(args) == 0

    assert len(merges) == 1 and merges[0]["gamma"] == 0.9 and merges[0]["size"] == "tiny"
    file = str(zoo / "pretrained" / "tiny-test.safetensors")
    assert resolved == ["tiny-test", file]  # the name by the CLI (recorded with its sha256), its file by the agent
    assert len(built) == 1 and built[0]["gamma"] == 0.9 and built[0]["pretrained"] == file
    agent = yaml.safe_load((tmp_path / RUN / "config.yml").read_text())["agent"]
    assert {key: agent[key] for key in merges[0] if key != "pretrained"} == {
        key: value for key, value in merges[0].items() if key != "pretrained"}


def test_run_name_names_the_run_folder_and_resumes_there(zoo, tmp_path, capsys):
    """``--run-name`` (a study's arm): the run goes to LOG_DIR/NAME, recorded in its settings, and ``--resume``
    with the same flags continues that folder."""
    args = ["train", "--env", DOT, "--pretrained", "none", *TINY, "--eval-freq", "0", "--checkpoint-freq", "10",
            "--run-name", "dot_fixed_s0", "--log-dir", str(tmp_path)]
    assert main([*args, "--steps", "10"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dot_fixed_s0"]
    config = yaml.safe_load((tmp_path / "dot_fixed_s0" / "config.yml").read_text())
    assert config["settings"]["run_name"] == "dot_fixed_s0" and config["variant"] == "scratch"
    assert main([*args, "--steps", "20", "--resume"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dot_fixed_s0"]
    assert json.loads((tmp_path / "dot_fixed_s0" / "checkpoints" / "latest.json").read_text())["num_timesteps"] == 20
    capsys.readouterr()
    _error(capsys, [*args[:-4], "--run-name", "a/b", "--log-dir", str(tmp_path)], "--run-name 'a/b': a folder name")


def test_evaluation_envs_step_together_and_an_older_run_resumes_with_one(zoo, tmp_path):
    """``--n-eval-envs``: the episodes are split among envs stepped together, env 0's as with one env; a run whose
    config.yml predates the setting resumes evaluating with one env, as it began."""
    base = ["train", "--env", DOT, "--pretrained", "tiny-test", *TINY, "--steps", "20", "--eval-freq", "10",
            "--eval-episodes", "3", "--checkpoint-freq", "10"]
    results = {}
    for n in (2, 1):
        log_dir = tmp_path / f"n{n}"
        assert main([*base, "--n-eval-envs", str(n), "--log-dir", str(log_dir)]) == 0
        config = yaml.safe_load((log_dir / RUN / "config.yml").read_text())
        assert config["settings"]["n_eval_envs"] == n
        with np.load(log_dir / RUN / "evaluations.npz") as evaluations:
            assert evaluations["results"].shape == (3, 3)  # steps 0, 10, 20; 3 episodes each
            results[n] = evaluations["results"]
    assert results[2][0, 0] == pytest.approx(results[1][0, 0], abs=1e-4)  # both seed env 0 alike at step 0
    assert not np.allclose(results[2][0, 1:], results[1][0, 1:])  # the other episodes: env 1 seeded, or env 0 again
    config_file = tmp_path / "n1" / RUN / "config.yml"
    config = yaml.safe_load(config_file.read_text())
    del config["settings"]["n_eval_envs"]
    config_file.write_text(yaml.safe_dump(config))
    assert main([*base, "--steps", "30", "--resume", str(tmp_path / "n1" / RUN)]) == 0
    assert yaml.safe_load(config_file.read_text())["settings"]["n_eval_envs"] == 1


def test_env_kwargs_and_tensorboard_log(zoo, tmp_path, capsys):
    log_dir, tensorboard = tmp_path / "runs", tmp_path / "tb"
    args = ["train", "--env", DOT, "--env-kwargs", "episode_length:30", "--pretrained", "tiny-test", *TINY,
            "--steps", "60", "--eval-freq", "30", "--eval-episodes", "1", "--checkpoint-freq", "0",
            "--log-dir", str(log_dir), "--tensorboard-log", str(tensorboard)]
    assert main(args) == 0
    run = log_dir / RUN
    assert yaml.safe_load((run / "config.yml").read_text())["settings"]["env_kwargs"] == {"episode_length": 30}
    with np.load(run / "evaluations.npz") as evaluations:
        assert (evaluations["ep_lengths"] == 30).all()  # the eval env got them too
    assert list((tensorboard / RUN).glob("events.out.tfevents.*")) and not list(run.glob("events.out.tfevents.*"))
    result = tmp_path / "eval.json"
    assert main(["eval", "--model", str(run), "--env", DOT, "--episodes", "1", "--json", str(result)]) == 0
    assert json.loads(result.read_text())["lengths"] == [30]  # the run's env kwargs by default
    assert main(["eval", "--model", str(run), "--env", DOT, "--episodes", "1", "--env-kwargs", "episode_length:20",
                 "--json", str(result)]) == 0
    assert json.loads(result.read_text())["lengths"] == [20]
    capsys.readouterr()
    _error(capsys, [*args[:5], "nope:1", *args[5:], "--seed", "1"],
           f"--env-kwargs {{'episode_length': 30, 'nope': 1}}: {DOT} does not take them")
    _error(capsys, ["eval", "--model", str(run), "--env", DOT, "--env-kwargs", "episode_length"], "expected KEY:VALUE")
    assert sorted(p.name for p in log_dir.iterdir()) == [RUN]  # the refused runs left no folder


@pytest.mark.slow  # a subprocess
def test_several_envs_run_in_subprocesses(tmp_path, capsys, monkeypatch):
    from vmbrl3_sb3 import VMBRL3

    args = ["train", "--env", DOT, "--pretrained", "none", *TINY, "--steps", "20", "--eval-freq", "0",
            "--checkpoint-freq", "0", "--log-dir", str(tmp_path)]
    with pytest.warns(UserWarning, match="recorded as variant 'scratch'"):
        assert main([*args, "--n-envs", "2"]) == 0
    run_dir = tmp_path / "tests.envs-DotEnv_scratch_s0"  # no pre-trained weights: a scratch run, named so
    model = VMBRL3.load(run_dir / "final_model.zip")
    assert model.num_timesteps == 20 and model.n_envs == 2 and model.variant == "scratch"
    assert yaml.safe_load((run_dir / "config.yml").read_text())["variant"] == "scratch"

    def workers_die(factories):
        raise EOFError

    monkeypatch.setattr("vmbrl3_sb3.app.envs.SubprocVecEnv", workers_die)
    _error(capsys, [*args, "--seed", "1", "--n-envs", "2"], f"--n-envs 2: {DOT} cannot be vectorised")


# ---------------------------------------------------------------------------------------------- eval, plot, imagine


def test_eval_writes_video_and_json(run, tmp_path, capsys):
    import imageio_ffmpeg

    from vmbrl3_sb3.app.video import video_codec

    video, result = tmp_path / "agent.mp4", tmp_path / "agent.json"
    argv = ["eval", "--model", str(run), "--env", DOT, "--episodes", "2", "--video", str(video)]
    assert main([*argv, "--json", str(result)]) == 0
    data = json.loads(result.read_text())
    assert data["env"] == DOT and data["lengths"] == [50, 50] and data["success_rate"] is None
    assert data["deterministic"] is True  # the default, as SB3's evaluate_policy and rl-zoo's enjoy
    assert data["mean_return"] == pytest.approx(np.mean(data["returns"]))
    assert data["std_return"] == pytest.approx(np.std(data["returns"]))
    assert video_codec(video) == "h264"  # browser-playable
    assert imageio_ffmpeg.count_frames_and_secs(str(video))[0] == 2 * 51  # reset frame + 50 steps, per episode
    reader = imageio_ffmpeg.read_frames(str(video))
    assert next(reader)["size"] == (256, 256)  # upscaled 4x
    reader.close()
    err = capsys.readouterr().err
    assert "episode 1/2: return" in err and "episode 2/2: return" in err and "video 102 frames" in err
    argv = ["eval", "--model", str(run), "--env", DOT, "--episodes", "1", "--stochastic", "--json", str(result)]
    assert main(argv) == 0
    assert json.loads(result.read_text())["deterministic"] is False


def test_eval_envs_step_together_and_each_episode_keeps_its_seed(run, tmp_path, capsys):
    """``vmbrl3 eval --n-envs``: episode k is reset with seed + k whichever env plays it, so 3 envs give the 1-env
    evaluation's episodes, in order; a video needs one env."""
    results = {}
    for n in (1, 3):
        out = tmp_path / f"n{n}.json"
        assert main(["eval", "--model", str(run), "--env", DOT, "--episodes", "5", "--seed", "7",
                     "--n-envs", str(n), "--json", str(out)]) == 0
        results[n] = json.loads(out.read_text())
        assert results[n]["n_envs"] == n and results[n]["lengths"] == [50] * 5
    assert len(set(results[1]["returns"])) > 1  # the seeds give different episodes
    np.testing.assert_allclose(results[3]["returns"], results[1]["returns"], rtol=1e-4, atol=1e-4)
    err = capsys.readouterr().err
    assert all(f"episode {k}/5: return" in err for k in range(1, 6))
    _error(capsys, ["eval", "--model", str(run), "--env", DOT, "--n-envs", "2", "--video", str(tmp_path / "v.mp4")],
           "--video shows the episodes one after another: use --n-envs 1")
    _error(capsys, ["eval", "--model", str(run), "--env", DOT, "--n-envs", "0"], "--n-envs must be positive")


def test_plot_curves_and_table(run, tmp_path):
    runs = []
    for name, variant, seed in [("a", "vmbrl3", 0), ("b", "vmbrl3", 1), ("c", "scratch", 0)]:
        shutil.copytree(run, tmp_path / name)
        config = yaml.safe_load((tmp_path / name / "config.yml").read_text())
        config.update(variant=variant, seed=seed, action_repeat=2)
        (tmp_path / name / "config.yml").write_text(yaml.safe_dump(config))
        runs.append(str(tmp_path / name))
    out = tmp_path / "curves.png"
    assert main(["plot", *runs, "--out", str(out), "--table"]) == 0
    assert matplotlib.image.imread(out).shape == (400, 600, 4)
    table = (tmp_path / "curves.md").read_text()
    assert "| tests.envs:DotEnv | vmbrl3 | return | 2 |" in table and "| scratch |" in table
    assert "interquartile mean" in table


def test_bootstrap_band_and_iqm():
    from vmbrl3_sb3.app.plotting import bootstrap_band, interquartile_mean

    assert interquartile_mean([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)
    assert interquartile_mean([2.0]) == 2.0
    values = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    low, high = bootstrap_band(values)
    assert (low <= values.mean(0)).all() and (values.mean(0) <= high).all() and (low < high).all()
    np.testing.assert_array_equal(bootstrap_band(values)[0], low)
    same = bootstrap_band(np.ones((3, 4)))
    np.testing.assert_array_equal(same[0], same[1])


def test_imagine_writes_a_labelled_strip(run, tmp_path):
    out = tmp_path / "strip.png"
    argv = ["imagine", "--model", str(run / "final_model.zip"), "--env", DOT, "--out", str(out), "--context", "3"]
    assert main([*argv, "--horizon", "4"]) == 0
    image = (matplotlib.image.imread(out) * 255).round().astype(np.uint8)
    assert image.shape == (HEADER_HEIGHT + 3 * 66 + 2, LABEL_WIDTH + 7 * 66 + 2, 3)  # truth / model / error rows
    assert (image[HEADER_HEIGHT:, LABEL_WIDTH + 3 * 66] == MARK).all()  # where imagination starts


# ---------------------------------------------------------------------------------------------- zoo, help, errors


def test_zoo_list_show_and_hyperparams(zoo, capsys):
    assert main(["zoo", "list"]) == 0
    out = capsys.readouterr().out
    table = out.split("\n\n")[0].splitlines()
    rows = {line.split()[0]: line.split() for line in table}
    assert rows["tiny-test"][1:4] == ["tiny", "yes", "tiny-test.safetensors"]
    assert rows["absent-small"][1:3] == ["small", "no"]
    assert "absent-small is missing; build it with:\n  vmbrl3 collect metaworld --out data/mw" in out
    assert main(["zoo", "show", "tiny-test"]) == 0
    assert f"present: {zoo / 'pretrained' / 'tiny-test.safetensors'}" in capsys.readouterr().out
    assert main(["zoo", "show", "absent-small"]) == 0
    assert "missing; build it with:\n  vmbrl3 collect" in capsys.readouterr().out
    assert main(["zoo", "hyperparams", "DMC-cheetah-run"]) == 0
    merged = yaml.safe_load(capsys.readouterr().out)
    assert merged["pretrained"] == "dmc-small" and merged["concat_embed"] is True
    assert main(["zoo", "hyperparams", "DMC-cheetah-run", "--size", "tiny"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["pretrained"] == "metaworld-tiny"  # the preset's checkpoint
    assert main(["zoo", "hyperparams", "MW-drawer-open"]) == 0
    merged = yaml.safe_load(capsys.readouterr().out)
    assert merged["pretrained"] == "metaworld-varied-small" and merged["concat_embed"] is False
    _error(capsys, ["zoo", "show", "tiny-tset"], "no pre-trained checkpoint 'tiny-tset' in the zoo; nearest: tiny-test")


@pytest.mark.slow  # a subprocess
def test_vmbrl3_help_in_a_subprocess():
    command = shutil.which("vmbrl3") or str(Path(sys.executable).with_name("vmbrl3"))  # the venv's, unactivated
    done = subprocess.run([command, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for command in ("collect", "pretrain", "train", "eval", "plot", "imagine", "zoo"):
        assert command in done.stdout


@pytest.mark.parametrize("command", ["collect", "pretrain", "train", "eval", "plot", "imagine", "zoo"])
def test_each_command_has_help_with_examples(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and f"vmbrl3 {command}" in out


def test_hyperparameters_are_parsed_as_yaml_and_checked():
    from vmbrl3_sb3.app.hyperparams import parse_hyperparams

    parsed = parse_hyperparams(["learning_rate=1e-4", "freeze_pretrained=false", "batch_size=8", "gamma=1",
                                "policy_kwargs={}", "pretrained=null"])
    assert parsed == {"learning_rate": 1e-4, "freeze_pretrained": False, "batch_size": 8, "gamma": 1.0,
                      "policy_kwargs": {}, "pretrained": None}
    assert isinstance(parsed["gamma"], float)
    with pytest.raises(ValueError, match=r"batch_size: expected int, got float 4\.5"):
        parse_hyperparams(["batch_size=4.5"])
    with pytest.raises(ValueError, match="expected bool, got int 1"):
        parse_hyperparams(["freeze_pretrained=1"])
    with pytest.raises(ValueError, match="set by --seed"):
        parse_hyperparams(["seed=1"])


@pytest.mark.parametrize("argv,match", [
    (["train", "--env", "DMC-chetah-run", "--size", "tiny"],
     "Unknown env id 'DMC-chetah-run'. Did you mean: DMC-cheetah-run"),
    (["train", "--env", "no_such_module:Env"], "cannot import 'no_such_module'"),
    (["train", "--env", DOT, "-p", "lerning_rate=1e-3"],
     "lerning_rate: unknown hyperparameter; nearest valid keys: learning_rate"),
    (["train", "--env", DOT, "-p", "batch_size=abc"], "-p batch_size: expected int, got str 'abc'"),
    (["train", "--env", DOT, "-p", "batch_size"], "expected key=value"),
    (["train", "--env", DOT, "--pretrained", "no-such-ckpt"], "unknown pre-trained checkpoint 'no-such-ckpt'"),
    (["train", "--resume", "."], "is not a vmbrl3 train run folder"),
    (["train", "--env", DOT, "--n-eval-envs", "0"], "--n-eval-envs must be positive, got 0"),
    (["eval", "--model", "missing.zip"], "no model at missing.zip"),
    (["imagine", "--model", "missing.zip", "--env", DOT, "--out", "x.png"], "no model at missing.zip"),
    (["plot", ".", "--out", "x.png"], "is not a vmbrl3 train run folder"),
])
def test_user_errors_are_one_line(argv, match, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent))
    err = _error(capsys, argv, match)
    assert len(err.strip().splitlines()) == 1, err


def test_missing_checkpoint_and_other_frame_size_errors(zoo, run, capsys, tmp_path):
    err = _error(capsys, ["train", "--env", DOT, "--pretrained", "absent-small", "--log-dir", str(tmp_path)],
                 "pre-trained checkpoint 'absent-small'")
    assert "vmbrl3 pretrain --data data/mw --out absent-small.safetensors" in err  # how to build it, below
    _error(capsys, ["eval", "--model", str(run), "--env", "test_cli:BigDotEnv"],
           "was trained on 64x64 observations, but test_cli:BigDotEnv gives 96x96")


def test_debug_shows_the_traceback():
    with pytest.raises(FileNotFoundError, match="no model at"):
        main(["--debug", "eval", "--model", "missing.zip"])
    with pytest.raises(FileNotFoundError):
        main(["eval", "--model", "missing.zip", "--debug"])



def test_collect_then_pretrain_through_the_cli(tmp_path):
    from vmbrl3_sb3.common.checkpoint import load_pretrained

    videos, out = tmp_path / "videos", tmp_path / "tiny.safetensors"
    assert main(["collect", "dmc", "--out", str(videos), "--tasks", "cheetah-run", "--episodes-per-task", "2",
                 "--max-frames", "24", "--no-progress"]) == 0
    assert len(list(videos.glob("**/*.npz"))) == 2
    assert main(["pretrain", "--data", str(videos), "--out", str(out), "--size", "tiny", "--steps", "2",
                 "--batch-size1", "8", "--batch-size2", "2", "--seq-len", "4", "--eval-every", "0",
                 "--log-dir", str(tmp_path / "logs")]) == 0
    checkpoint = load_pretrained(out)
    assert checkpoint.config["size"] == "tiny" and checkpoint.task_agnostic


def test_a_variant_has_one_color_in_every_panel():
    from vmbrl3_sb3.app.plotting import Curve, figure

    def curve(env, variant):
        return Curve(Path("."), env, variant, 0, np.array([0.0, 10.0]), np.array([0.0, 1.0]), "return")

    fig = figure([curve("A", "vmbrl3"), curve("A", "scratch"), curve("B", "scratch")])
    colors = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            colors.setdefault(line.get_label().split()[0], set()).add(line.get_color())
    assert colors["scratch"] and len(colors["scratch"]) == 1 and colors["scratch"] != colors["vmbrl3"]


@pytest.mark.slow  # a subprocess
def test_a_run_without_pre_trained_weights_warns_once_in_one_line(tmp_path):
    """What a user sees: one ``vmbrl3: warning: ...`` line, not a Python warning with a file path, nor two."""
    code = ("import sys\nfrom vmbrl3_sb3.app.cli import main\n"
            f"sys.exit(main(['train', '--env', 'tests.envs:DotEnv', '--pretrained', 'none', *{TINY!r}, '--steps', "
            f"'10', '--eval-freq', '0', '--checkpoint-freq', '0', '--log-dir', {str(tmp_path)!r}]))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).resolve().parent.parent)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [line for line in done.stderr.splitlines() if "no pre-trained checkpoint" in line]
    assert len(lines) == 1 and lines[0].startswith("vmbrl3: warning: no pre-trained checkpoint for tests.envs:DotEnv")
