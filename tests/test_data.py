"""Video collection (Meta-world, DMC) and the datasets that read it back (npz and real video files)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from vmbrl3_sb3.common.io import atomic_save_npz
from vmbrl3_sb3.pretraining.collect import (
    add_collect_arguments,
    collect_dmc,
    collect_metaworld,
    run_collect,
    scripted_actions,
)
from vmbrl3_sb3.pretraining.data import FrameDataset, SequenceDataset, VideoFolder

CAMERAS = ["corner2", "topview"]
pytestmark = pytest.mark.filterwarnings("ignore:Constant.*may be too high")  # metaworld's scripted policies


@pytest.fixture(scope="module")
def mw_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Meta-world: 2 tasks x 1 episode x 2 cameras of 20 simulator frames (11 video frames), through the CLI."""
    import argparse

    out = tmp_path_factory.mktemp("mw")
    parser = argparse.ArgumentParser()
    add_collect_arguments(parser)
    args = parser.parse_args(["metaworld", "--out", str(out), "--tasks", "reach,drawer-open", "--exclude",
                              "drawer-open,door-open", "--cameras", ",".join(CAMERAS), "--episodes-per-task", "2",
                              "--max-frames", "20", "--no-progress"])
    stats = run_collect(args)
    assert stats["episodes"] == 2 and stats["frames"] == 2 * 2 * 11
    return out


def test_metaworld_collection(mw_dir: Path) -> None:
    manifest = json.loads((mw_dir / "manifest.json").read_text())
    assert manifest["source"] == "metaworld" and manifest["tasks"] == ["reach"]
    assert manifest["held_out_tasks"] == ["drawer-open", "door-open"]
    assert len(manifest["episodes"]) == 4
    seeds = set()
    for entry in manifest["episodes"]:
        with np.load(mw_dir / entry["file"], allow_pickle=False) as z:
            frames = z["frames"]
            assert frames.shape == (11, 64, 64, 3) and frames.dtype == np.uint8
            assert z["actions"].shape == (10, 4) and np.abs(z["actions"]).max() <= 1
            assert z["success"].shape == (10,) and str(z["camera"]) == entry["camera"]
        assert entry["length"] == 11 and entry["task"] == "reach" and isinstance(entry["success"], bool)
        assert frames.std() > 10  # a rendered scene, not a blank frame
        seeds.add(entry["seed"])
    assert len(seeds) == 2  # two rollouts, each seen by both cameras
    views = [np.load(mw_dir / f"reach__{c}__0000.npz")["frames"] for c in CAMERAS]
    assert not np.array_equal(views[0], views[1])


def test_extra_cameras_are_what_the_agent_sees(mw_dir: Path) -> None:
    """The second camera is rendered from the first camera's physics: it equals that camera's own env."""
    import wrappers

    with np.load(mw_dir / "reach__topview__0001.npz") as z:
        frames, actions, seed = z["frames"], z["actions"], int(z["seed"])
    env = wrappers.MetaWorldPixelEnv("reach", camera="topview", time_limit=20)
    obs, _ = env.reset(seed=seed)
    replay = [obs] + [env.step(a)[0] for a in actions]
    env.close()
    np.testing.assert_array_equal(np.stack(replay), frames)


def test_collection_resumes(mw_dir: Path) -> None:
    """A rerun skips what is there; a lost file or manifest entry is redone or recovered; settings must match."""
    manifest_path = mw_dir / "manifest.json"
    before = json.loads(manifest_path.read_text())
    kwargs = dict(tasks=["reach"], cameras=CAMERAS, episodes_per_task=2, max_frames=20, progress=False)
    assert collect_metaworld(mw_dir, **kwargs)["episodes"] == 0
    (mw_dir / "reach__corner2__0001.npz").unlink()  # interrupted before this camera was written
    with pytest.warns(UserWarning, match="listed in manifest.json but missing: reach__corner2__0001.npz"):
        assert len(VideoFolder(mw_dir)) == 3
    data = json.loads(manifest_path.read_text())
    data["episodes"] = [e for e in data["episodes"] if e["file"] != "reach__topview__0000.npz"]
    manifest_path.write_text(json.dumps(data))  # file written, manifest not yet updated
    assert collect_metaworld(mw_dir, **kwargs)["episodes"] == 1
    after = json.loads(manifest_path.read_text())
    assert [e["file"] for e in after["episodes"]] == [e["file"] for e in before["episodes"]]
    assert after["episodes"] == before["episodes"]  # the same seeds give the same episodes
    with pytest.raises(ValueError, match="other settings"):
        collect_metaworld(mw_dir, **{**kwargs, "max_frames": 30})


def test_metaworld_mixed_policy(tmp_path: Path) -> None:
    """``mixed`` cycles expert, smooth (exploratory) and random episodes; the scripted ones replay from the seed."""
    stats = collect_metaworld(tmp_path, tasks=["reach"], cameras=["corner2"], episodes_per_task=3, max_frames=20,
                              policy="mixed", progress=False)
    assert stats["episodes"] == 3
    assert json.loads((tmp_path / "manifest.json").read_text())["policy"] == "mixed"
    actions = {}
    for episode in range(3):
        with np.load(tmp_path / f"reach__corner2__{episode:04d}.npz") as z:
            actions[episode], seed = z["actions"], int(z["seed"])
        if episode:
            kind = ("expert", "smooth", "random")[episode]
            planned = scripted_actions(kind, 10, 4, np.random.default_rng(seed))
            np.testing.assert_array_equal(actions[episode], planned)
    assert not np.allclose(actions[0], scripted_actions("smooth", 10, 4, np.random.default_rng(0)))
    with pytest.raises(ValueError, match="unknown Meta-world policy"):
        collect_metaworld(tmp_path / "bad", tasks=["reach"], policy="sine", progress=False)


def test_dmc_collection(tmp_path: Path) -> None:
    stats = collect_dmc(tmp_path, ["cheetah-run"], episodes_per_task=3, max_frames=16, progress=False)
    assert stats["episodes"] == 3
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["source"] == "dmc" and manifest["policy"] == "mixed"
    for entry in manifest["episodes"]:
        with np.load(tmp_path / entry["file"]) as z:
            assert z["frames"].shape == (9, 64, 64, 3) and z["actions"].shape == (8, 6)
        assert entry["success"] is None and entry["camera"] == "default"
    folder = VideoFolder(tmp_path)
    assert len(folder) == 3 and folder.describe()["tasks"] == ["cheetah-run"]
    assert not np.array_equal(folder.frames(0)[-1], folder.frames(1)[-1])


@pytest.mark.parametrize("kind", ["random", "smooth", "sine"])
def test_scripted_actions(kind: str) -> None:
    actions = scripted_actions(kind, 200, 3, np.random.default_rng(0))
    assert actions.shape == (200, 3) and actions.dtype == np.float32 and np.abs(actions).max() <= 1
    assert actions.std() > 0.2
    step = np.abs(np.diff(actions, axis=0)).mean()
    assert (step < 0.6) == (kind != "random")  # smooth and sine change slowly


def moving_square(length: int, seed: int, size: int = 64) -> np.ndarray:
    """(length, size, size, 3) uint8: a colored square moving across a dark background."""
    rng = np.random.default_rng(seed)
    frames = np.full((length, size, size, 3), 20, np.uint8)
    color, (y, x), (vy, vx) = rng.integers(80, 256, 3), rng.integers(0, size - 12, 2), rng.choice([-2, 2], 2)
    for t in range(length):
        frames[t, y : y + 12, x : x + 12] = color
        y, x = y + vy, x + vx
        if not 0 <= y <= size - 12:
            vy, y = -vy, int(np.clip(y, 0, size - 12))
        if not 0 <= x <= size - 12:
            vx, x = -vx, int(np.clip(x, 0, size - 12))
    return frames


def write_mp4(path: Path, frames: np.ndarray, size: tuple[int, int] = (80, 60)) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, size)
    assert writer.isOpened()
    for frame in frames:
        writer.write(cv2.cvtColor(cv2.resize(frame, size), cv2.COLOR_RGB2BGR))
    writer.release()


def test_video_files_and_bad_files(tmp_path: Path) -> None:
    """A real .mp4 loads (centre-cropped, resized); corrupt, empty and too short files are skipped, named."""
    frames = moving_square(20, 0)
    write_mp4(tmp_path / "clip.mp4", frames)
    (tmp_path / "corrupt.mp4").write_bytes(b"not a video" * 100)
    (tmp_path / "empty.avi").write_bytes(b"")
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / ".clip2.npz.3f2a.tmp").write_bytes(b"half-written")  # atomic writes leave only such names
    atomic_save_npz(tmp_path / "short.npz", frames=frames[:2])
    with pytest.warns(UserWarning) as record:
        folder = VideoFolder(tmp_path, min_length=3)
    message = str(record[0].message)
    for name in ("corrupt.mp4", "empty.avi", "broken.npz", "short.npz"):
        assert name in message
    assert "clip.mp4" not in message and ".tmp" not in message
    assert len(folder) == 1 and folder.videos[0].length == 20
    decoded = folder.frames(0)
    assert decoded.shape == (20, 64, 64, 3) and decoded.dtype == np.uint8
    # mp4v is lossy: compare to the source cropped to its centre 60x60 square
    expected = np.stack([cv2.resize(cv2.resize(f, (80, 60))[:, 10:70], (64, 64), interpolation=cv2.INTER_AREA)
                         for f in frames])
    assert np.abs(decoded.astype(int) - expected).mean() < 8


def test_empty_folder_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="vmbrl3 collect") as err:
        VideoFolder(tmp_path)
    assert str(tmp_path) in str(err.value)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        VideoFolder(tmp_path / "missing")


@pytest.fixture(scope="module")
def mixed_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Uncompressed npz (memory-mapped), compressed and channel-first npz, and an mp4."""
    root = tmp_path_factory.mktemp("mixed")
    for i in range(4):
        atomic_save_npz(root / f"ep{i}.npz", frames=moving_square(30 + i, i))
    atomic_save_npz(root / "packed.npz", compress=True, obs=moving_square(25, 7).transpose(0, 3, 1, 2))
    (root / "sub").mkdir()
    write_mp4(root / "sub" / "clip.mp4", moving_square(24, 9), (64, 64))
    return root


def test_datasets(mixed_dir: Path) -> None:
    folder = VideoFolder(mixed_dir)
    assert len(folder) == 6 and folder.num_frames == 30 + 31 + 32 + 33 + 25 + 24
    assert [v.memmap is not None for v in folder.videos] == [True] * 4 + [False, False]
    np.testing.assert_array_equal(folder.frames(4), moving_square(25, 7))
    frames = FrameDataset(folder)
    assert len(frames) == folder.num_frames
    item = frames[31]  # second frame of ep1
    assert item.shape == (3, 64, 64) and item.dtype == torch.uint8
    np.testing.assert_array_equal(item.permute(1, 2, 0).numpy(), moving_square(31, 1)[1])
    seqs = SequenceDataset(folder, 24)
    assert len(seqs) == sum(v.length - 23 for v in folder.videos)
    for k in (0, 6, len(seqs) - 1):
        video, start = seqs.locate(k)
        window = seqs[k]
        assert window.shape == (24, 3, 64, 64) and window.dtype == torch.uint8
        np.testing.assert_array_equal(window.permute(0, 2, 3, 1).numpy(), folder.frames(video)[start : start + 24])
    with pytest.warns(UserWarning, match="shorter than seq_len=26"):
        assert len(SequenceDataset(folder, 26).indices) == 4
    with pytest.raises(ValueError, match="seq-len"), pytest.warns(UserWarning, match="shorter"):
        SequenceDataset(folder, 100)


def test_lru_cache_and_workers(mixed_dir: Path) -> None:
    """With no room to keep decoded videos they are decoded again on demand; workers give the same batches."""
    small = VideoFolder(mixed_dir, cache_bytes=0)
    big = VideoFolder(mixed_dir)
    assert not small._decoded and len(big._decoded) == 2
    for i in range(len(big)):
        np.testing.assert_array_equal(small.frames(i), big.frames(i))
    data = SequenceDataset(small, 10)
    order = list(range(0, len(data), 7))
    serial = torch.stack([data[i] for i in order])
    loader = DataLoader(data, batch_size=len(order), sampler=order, num_workers=2)
    np.testing.assert_array_equal(next(iter(loader)).numpy(), serial.numpy())


def test_split_keeps_rollouts_together(mw_dir: Path) -> None:
    folder = VideoFolder(mw_dir)
    train, val = folder.split(0.5, seed=0)
    assert sorted(train + val) == list(range(len(folder))) and len(val) == 2
    assert len({folder.videos[i].rollout for i in val}) == 1  # both cameras of one rollout
    assert folder.split(0.5, seed=0) == (train, val)
    assert {tuple(folder.split(0.5, seed=s)[1]) for s in range(8)} == {(0, 2), (1, 3)}
    info = folder.describe()
    assert info["tasks"] == ["reach"] and info["cameras"] == sorted(CAMERAS)
    assert info["held_out_tasks"] == ["drawer-open", "door-open"] and info["frames"] == 44
