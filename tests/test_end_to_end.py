"""Collect -> pre-train -> register by name -> VMBRL3(..., pretrained=name) learns on a Meta-world task."""

import shutil

import pytest
import yaml

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.common.zoo import ZOO_DIR, resolve_pretrained, sha256_of
from vmbrl3_sb3.pretraining.collect import collect_metaworld
from vmbrl3_sb3.pretraining.pretrain import main as pretrain_main

#: slow: all three stages
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore:Constant.*may be too high")]


def test_collect_pretrain_load_by_name_learn(tmp_path, monkeypatch):
    data, zoo = tmp_path / "videos", tmp_path / "zoo"
    collect_metaworld(data, ["reach", "push"], cameras=["corner2"], episodes_per_task=2, max_frames=40,
                      progress=False)
    ckpt = zoo / "pretrained" / "mine.safetensors"
    pretrain_main(["--data", str(data), "--out", str(ckpt), "--size", "tiny", "--stage", "all", "--steps1", "4",
                   "--steps2", "2", "--batch-size1", "8", "--batch-size2", "2", "--seq-len", "8",
                   "--eval-batches", "1", "--log-dir", str(tmp_path / "logs")])
    entry = {"file": ckpt.name, "sha256": sha256_of(ckpt), "size": "tiny", "encoder": "conv_mae"}
    (zoo / "pretrained.yml").write_text(yaml.safe_dump({"mine": entry}))
    shutil.copy(ZOO_DIR / "vmbrl3.yml", zoo / "vmbrl3.yml")  # $VMBRL3_ZOO holds both files
    monkeypatch.setenv("VMBRL3_ZOO", str(zoo))
    monkeypatch.setenv("VMBRL3_HOME", str(tmp_path / "cache"))
    assert resolve_pretrained("mine") == ckpt
    model = VMBRL3("MW-drawer-open", size="tiny", pretrained="mine", learning_starts=60, batch_size=2,
                   batch_length=16, pretrain_gradient_steps=2, mae_batch_size=16, buffer_size=2000, seed=0,
                   encoder_warmup_steps=0, encoder_lr_warmup=0)
    before = {k: v.clone() for k, v in model.policy.world_model.task_agnostic.state_dict().items()}
    model.learn(80)
    assert model._n_updates >= 2 and model.frozen
    after = model.policy.world_model.task_agnostic.state_dict()
    assert all((after[k] == v).all() for k, v in before.items())
