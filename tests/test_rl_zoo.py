"""The rl-baselines3-zoo hyperparameter file generated from zoo_configs/vmbrl3.yml, read by rl-zoo's own loader,
and an ``rl_zoo3.train`` run of VMBRL3 on it."""

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.app.rl_zoo import rl_zoo_hyperparams, write_rl_zoo_hyperparams
from vmbrl3_sb3.common.zoo import hyperparams, zoo_arguments

pytestmark = pytest.mark.slow  # rl-zoo's training

pytest.importorskip("rl_zoo3")
TESTS = Path(__file__).resolve().parent
DEFAULTS = VMBRL3.defaults()


def _rl_zoo_reads(config: Path, env_id: str, tmp_path: Path) -> tuple[dict, int]:
    """rl-zoo's ExperimentManager reading ``config`` for ``env_id``: the entry it uses and its n_timesteps."""
    from rl_zoo3.exp_manager import ExperimentManager

    manager = ExperimentManager(argparse.Namespace(), "vmbrl3", env_id, str(tmp_path / "logs"), config=str(config))
    entry, _ = manager.read_hyperparameters()
    entry = dict(entry)
    manager._preprocess_hyperparams(dict(entry))  # the step that raised KeyError: 'n_timesteps' on vmbrl3.yml
    return entry, manager.n_timesteps


def test_rl_zoo_reads_the_generated_file(tmp_path):
    import wrappers

    out = tmp_path / "hyperparams" / "vmbrl3.yml"
    assert main(["zoo", "rl-zoo", "--out", str(out), "--n-timesteps", "100000"]) == 0
    table = yaml.safe_load(out.read_text())
    assert set(wrappers.DMC_IDS) | set(wrappers.MW_IDS) | {"default"} <= set(table)
    assert "dmc" not in table and "metaworld" not in table  # rl-zoo has no groups
    for env_id in ("DMC-cheetah-run", "MW-drawer-open"):
        entry, steps = _rl_zoo_reads(out, env_id, tmp_path)
        assert entry == {"n_timesteps": 100000, "policy": "VMBRL3Policy", **zoo_arguments(env_id, {}, DEFAULTS)}
        assert steps == 100000
    assert _rl_zoo_reads(out, "DMC-cheetah-run", tmp_path)[0]["pretrained"] == "dmc-small"
    assert _rl_zoo_reads(out, "DMC-cheetah-run", tmp_path)[0].get("concat_embed", DEFAULTS["concat_embed"]) is True
    assert _rl_zoo_reads(out, "MW-drawer-open", tmp_path)[0]["pretrained"] == "metaworld-varied-small"
    assert _rl_zoo_reads(out, "MW-drawer-open", tmp_path)[0]["concat_embed"] is False
    other, _ = _rl_zoo_reads(out, "Pendulum-v1", tmp_path)  # an id it does not list: rl-zoo's `default`
    assert other == {"n_timesteps": 100000, "policy": "VMBRL3Policy", **zoo_arguments("Pendulum-v1", {}, DEFAULTS)}
    assert "concat_embed" not in other and hyperparams("Pendulum-v1") == {}


def test_the_generator_follows_the_zoo_and_refuses_groups(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "zoo"
    folder.mkdir()
    (folder / "vmbrl3.yml").write_text(yaml.safe_dump({
        "default": {"size": "tiny", "batch_size": 8}, "dmc": {"concat_embed": True},
        "DMC-walker-walk": {"batch_size": 4}, "My-env-v0": {"variant": "scratch", "pretrained": "x"}}))
    monkeypatch.setenv("VMBRL3_ZOO", str(folder))
    table = rl_zoo_hyperparams(["DMC-walker-walk", "My-env-v0"], n_timesteps=50)
    assert table["DMC-walker-walk"] == {"n_timesteps": 50, "policy": "VMBRL3Policy", "size": "tiny", "batch_size": 4,
                                        "concat_embed": True, "pretrained": None, "variant": "scratch"}
    assert table["My-env-v0"]["pretrained"] is None  # scratch: no checkpoint, as VMBRL3.from_zoo reads it
    assert "My-env-v0" in rl_zoo_hyperparams(n_timesteps=1)  # the zoo's own ids are listed too
    monkeypatch.delenv("VMBRL3_ZOO")
    presets = {size: rl_zoo_hyperparams(["DMC-cheetah-run"], size=size)["DMC-cheetah-run"]
               for size in ("tiny", "small")}
    assert presets["small"]["pretrained"] == zoo_arguments("DMC-cheetah-run", {"size": "small"}, DEFAULTS)["pretrained"]
    assert presets["tiny"]["pretrained"] == zoo_arguments("DMC-cheetah-run", {"size": "tiny"}, DEFAULTS)["pretrained"]
    assert presets["tiny"]["size"] == "tiny" and presets["tiny"]["pretrained"] != presets["small"]["pretrained"]
    assert main(["zoo", "rl-zoo", "--out", str(tmp_path / "x.yml"), "--env", "dmc"]) == 2
    assert "'dmc' is a group of vmbrl3.yml, not an env id" in capsys.readouterr().err
    assert main(["zoo", "rl-zoo", "--out", str(tmp_path / "x.yml"), "--n-timesteps", "0"]) == 2
    assert not (tmp_path / "x.yml").exists()


def test_rl_zoo_train_runs_vmbrl3(tmp_path, monkeypatch):
    """`rl_zoo3.train --algo vmbrl3` with ALGOS["vmbrl3"] = VMBRL3 trains a tiny agent and saves it."""
    from vmbrl3_sb3 import VMBRL3

    folder = tmp_path / "zoo"
    folder.mkdir()
    tiny = {"learning_starts": 100, "batch_size": 4, "batch_length": 16, "pretrain_gradient_steps": 1,
            "mae_batch_size": 16, "buffer_size": 2000, "encoder_warmup_steps": 0, "encoder_lr_warmup": 0}
    (folder / "vmbrl3.yml").write_text(yaml.safe_dump({"default": {"size": "tiny"}, "VMBRL3Dot-v0": tiny}))
    (tmp_path / "dot_ids.py").write_text('import gymnasium as gym\n\ngym.register("VMBRL3Dot-v0", "envs:DotEnv")\n')
    config = tmp_path / "vmbrl3.yml"
    monkeypatch.setenv("VMBRL3_ZOO", str(folder))
    write_rl_zoo_hyperparams(config, env_ids=["VMBRL3Dot-v0"], n_timesteps=120)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(TESTS)])}
    code = ("from rl_zoo3.utils import ALGOS; from vmbrl3_sb3 import VMBRL3; ALGOS['vmbrl3'] = VMBRL3; "
            "from rl_zoo3.train import train; train()")
    argv = [sys.executable, "-c", code, "--algo", "vmbrl3", "--env", "VMBRL3Dot-v0", "--gym-packages", "dot_ids",
            "--conf-file", str(config), "-f", str(tmp_path / "logs"), "--eval-freq", "-1", "--seed", "0"]
    done = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    model = VMBRL3.load(tmp_path / "logs" / "vmbrl3" / "VMBRL3Dot-v0_1" / "VMBRL3Dot-v0.zip")
    assert model.num_timesteps == 120 and model.size == "tiny" and model.batch_size == 4
