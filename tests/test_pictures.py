"""Pictures: the labelled imagination strip (truth / model / error), the MAE reconstruction grid, and both in
tensorboard from the Python API (ImageLogCallback) without changing what training computes."""

import matplotlib.image
import numpy as np
import torch
from envs import DotEnv

from vmbrl3_sb3 import VMBRL3
from vmbrl3_sb3.agent.image_callback import ImageLogCallback
from vmbrl3_sb3.agent.imagine import error_frames, make_strip
from vmbrl3_sb3.common.images import HEADER_HEIGHT, LABEL_WIDTH, MARK

TINY = {"size": "tiny", "learning_starts": 100, "batch_size": 4, "batch_length": 16, "pretrain_gradient_steps": 1,
        "mae_batch_size": 16, "buffer_size": 2000, "encoder_warmup_steps": 0, "encoder_lr_warmup": 0}


def _cell(strip, row, col, side=64, pad=2):
    y, x = HEADER_HEIGHT + pad + row * (side + pad), LABEL_WIDTH + pad + col * (side + pad)
    return strip[y : y + side, x : x + side]


def test_the_strip_has_truth_model_and_error_rows_with_labels():
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)
    model = rng.integers(0, 256, (6, 3, 64, 64), dtype=np.uint8)  # channel-first is accepted too
    strip = make_strip(truth, model, context=2)
    assert strip.shape == (HEADER_HEIGHT + 3 * 66 + 2, LABEL_WIDTH + 6 * 66 + 2, 3)
    np.testing.assert_array_equal(_cell(strip, 0, 4), truth[4])
    np.testing.assert_array_equal(_cell(strip, 1, 4), model[4].transpose(1, 2, 0))
    np.testing.assert_array_equal(_cell(strip, 2, 4), error_frames(truth[4], model[4].transpose(1, 2, 0)))
    assert (strip[HEADER_HEIGHT:, LABEL_WIDTH + 2 * 66] == MARK).all()  # the red line before frame 2
    assert (strip[HEADER_HEIGHT:, :LABEL_WIDTH] < 128).any() and (strip[:HEADER_HEIGHT, LABEL_WIDTH:] < 128).any()
    same = error_frames(truth, truth)
    assert (same == 127).all()  # no error: mid-gray
    assert error_frames(np.zeros((1, 1, 1, 3), np.uint8), np.full((1, 1, 1, 3), 255, np.uint8)).item(0) == 255


def _trained(callback=None, tensorboard_log=None):
    model = VMBRL3(DotEnv(), seed=0, tensorboard_log=tensorboard_log, **TINY)
    model.learn(130, callback=callback)
    return model


def test_learn_logs_the_pictures_to_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator

    callback = ImageLogCallback(log_freq=60, context=3, horizon=4, n_frames=5, save_dir=tmp_path / "png")
    _trained(callback, tensorboard_log=str(tmp_path / "tb"))
    assert callback.logged_at == [60, 120, 130]  # every 60 steps and at the end
    (events_dir,) = (tmp_path / "tb").iterdir()
    events = EventAccumulator(str(events_dir), size_guidance={IMAGES: 0})
    events.Reload()
    assert {"images/imagination", "images/mae_reconstruction"} <= set(events.Tags()["images"])
    assert [e.step for e in events.Images("images/imagination")] == [60, 120, 130]
    strip = matplotlib.image.imread(tmp_path / "png" / "imagination.png")
    assert strip.shape[:2] == (HEADER_HEIGHT + 3 * 66 + 2, LABEL_WIDTH + 7 * 66 + 2)
    mae = matplotlib.image.imread(tmp_path / "png" / "mae_reconstruction.png")
    assert mae.shape[:2] == (HEADER_HEIGHT + 3 * 66 + 2, LABEL_WIDTH + 5 * 66 + 2)


def test_the_pictures_do_not_change_training():
    plain = _trained()
    pictured = _trained(ImageLogCallback(log_freq=50, context=3, horizon=4))
    assert plain._n_updates == pictured._n_updates >= 1
    pairs = zip(plain.policy.named_parameters(), pictured.policy.parameters(), strict=True)
    for (key, a), b in pairs:
        assert torch.equal(a, b), key
