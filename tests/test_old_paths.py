"""What was written before the layers still works: the old module paths, ``python -m`` of them, and an agent zip
whose ``data`` the code before them saved (commit 5e8683c: ``tests/data/agent_*_5e8683c.json*``)."""

from __future__ import annotations

import gzip
import importlib
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from envs import DotEnv

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3._old_paths import OLD_PATHS
from vmbrl3_sb3.agent.policies import VMBRL3Policy

DATA = Path(__file__).resolve().parent / "data"
ROOT = DATA.parent.parent
#: The settings the old zip was saved with (``learn(24)`` on DotEnv, seed 1: 25 steps).
OLD_AGENT = dict(seed=1, size="tiny", learning_starts=20, batch_size=2, batch_length=8, pretrain_gradient_steps=1,
                 buffer_size=200, mae_batch_size=4)


@pytest.mark.parametrize("old", sorted(OLD_PATHS))
def test_an_old_module_path_is_the_new_module(old):
    assert importlib.import_module(old) is importlib.import_module(OLD_PATHS[old])


@pytest.mark.slow  # a subprocess
def test_python_m_of_an_old_path_runs_the_new_module():
    for old in ("vmbrl3_sb3.cli", "vmbrl3_sb3.pretrain"):
        result = subprocess.run([sys.executable, "-m", old, "--help"], capture_output=True, text=True, cwd=ROOT,
                                timeout=120)
        assert result.returncode == 0 and result.stdout.startswith("usage: vmbrl3"), result.stderr[-2000:]


def test_an_agent_zip_saved_before_the_layers_loads(tmp_path):
    old_data = gzip.decompress((DATA / "agent_data_5e8683c.json.gz").read_bytes())
    assert json.loads(old_data)["policy_class"]["__module__"] == "vmbrl3_sb3.policies"  # the old path, really
    fresh = tmp_path / "fresh.zip"
    VMBRL3(DotEnv(), **OLD_AGENT).save(fresh)
    old = tmp_path / "old.zip"  # the tensors of a fresh agent of the same settings under the old code's data
    with zipfile.ZipFile(fresh) as src, zipfile.ZipFile(old, "w", zipfile.ZIP_DEFLATED) as dst:
        for member in src.namelist():
            replaced = {"data": old_data, "vmbrl3_safe.json": (DATA / "agent_safe_5e8683c.json").read_bytes()}
            dst.writestr(member, replaced.get(member) or src.read(member))
    model = VMBRL3.load(old)
    assert isinstance(model.policy, VMBRL3Policy) and model.num_timesteps == 25
    action, _ = model.predict(np.zeros((1, 3, 64, 64), np.uint8), None, np.array([True]), deterministic=True)
    assert action.shape == (1, 1)
