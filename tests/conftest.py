"""Test settings: few threads (2-core CI machines), headless rendering chosen by ``wrappers``."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")

import torch  # noqa: E402

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
