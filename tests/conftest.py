"""Test settings: one torch thread per test process (2-core machines whose host steals time: 2 threads that wait
on each other run many times slower than 1), test files spread over one process per core (pytest-xdist, ``-n auto
--dist loadfile --no-loadscope-reorder`` in setup.cfg, the long files first; ``-n 0`` runs them in one), headless
rendering chosen by ``wrappers``."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
# No test reaches the internet: the Hugging Face client's default endpoint is a closed loopback port (hub tests
# pass their own 127.0.0.1 server), and it sends no telemetry.
os.environ["HF_ENDPOINT"] = "http://127.0.0.1:9"
os.environ["HF_HUB_DISABLE_TELEMETRY"] = "1"

import torch  # noqa: E402

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


import pytest  # noqa: E402

MAX_WORKERS = 4  # each worker holds torch, MuJoCo and its envs (~1 GB), and some tests start two training runs


def pytest_xdist_auto_num_workers(config) -> int:
    """``-n auto``: one worker per usable core, at most ``MAX_WORKERS``."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS))


def pytest_collection_modifyitems(config, items) -> None:
    """The files holding a ``slow`` test first (each file's tests in their order), so that ``--dist loadfile``
    hands the long files out first and the many short ones even out the workers at the end. xdist's own order
    (the files with the most tests first) leaves the benchmarks' files, few tests and the longest, for last, and
    one worker idle while the other runs them."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A stage-1+2 checkpoint of the tiny preset with random weights (the format, not the learning)."""
    from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
    from vmbrl3_sb3.common.checkpoint import model_config, save_pretrained
    from vmbrl3_sb3.common.presets import get_preset
    from vmbrl3_sb3.nets import make_encoder

    torch.manual_seed(123)
    preset = get_preset("tiny")
    encoder = make_encoder("conv_mae", preset)
    task_agnostic = TaskAgnosticModel(encoder.num_tokens, encoder.token_dim, preset)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    save_pretrained(path, encoder, task_agnostic, model_config("tiny", encoder, task_agnostic))
    return path
