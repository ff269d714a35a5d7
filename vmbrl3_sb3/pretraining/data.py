"""Pre-training videos read back as datasets (they are made by :mod:`vmbrl3_sb3.pretraining.collect`).

:class:`VideoFolder` indexes a folder of ``.npz`` episodes and/or ``.mp4``/``.avi``/``.webm`` files
(OpenCV, centre-cropped to a square and resized with ``INTER_AREA``). Uncompressed ``.npz`` frames are
memory-mapped (the OS page cache shares them between DataLoader workers); other files are decoded whole,
kept in RAM when they fit in ``cache_bytes``, else in a per-process LRU cache of that size.
:class:`FrameDataset` yields single frames (3, H, W) for stage 1, :class:`SequenceDataset` windows
(T, 3, H, W) for stage 2, both uint8. :meth:`VideoFolder.split` holds out whole rollouts (all cameras of
one episode together), deterministically from a seed.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

MANIFEST = "manifest.json"
FORMAT = "vmbrl3-videos-1"
VIDEO_EXTENSIONS = (".mp4", ".avi", ".webm")
COLLECT_HINT = "vmbrl3 collect metaworld --out DIR (or vmbrl3 collect dmc --out DIR --tasks cheetah-run,...)"


def episode_entry(path: Path) -> dict[str, Any] | None:
    """The manifest entry of an episode file written by a run that stopped before updating the manifest."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {
                "file": path.name, "task": str(z["task"]), "camera": str(z["camera"]), "length": len(z["frames"]),
                "seed": int(z["seed"]), "episode": int(z["episode"]), "rollout": str(z["rollout"]),
                "success": bool(z["success"].any()) if "success" in z and len(z["success"]) else None,
            }
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def to_square(frame: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop an (H, W, 3) frame to a square and resize it to (size, size, 3) with ``INTER_AREA``."""
    import cv2

    h, w = frame.shape[:2]
    if h != w:
        side = min(h, w)
        y, x = (h - side) // 2, (w - side) // 2
        frame = frame[y : y + side, x : x + side]
    if frame.shape[0] != size:
        frame = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(frame)


def decode_video(path: Path, size: int) -> np.ndarray:
    """All frames of a video file as RGB (T, size, size, 3) uint8; ValueError if it cannot be read."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError("OpenCV cannot open it")
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(to_square(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), size))
    finally:
        cap.release()
    if not frames:
        raise ValueError("no frames could be decoded")
    return np.stack(frames)


def _npz_frames_key(path: Path) -> str:
    """Name of the frames array in an ``.npz``: ``frames``, else its only 4-d array."""
    with zipfile.ZipFile(path) as zf:
        names = [n.removesuffix(".npy") for n in zf.namelist()]
    if "frames" in names:
        return "frames"
    with np.load(path, allow_pickle=False) as z:
        four_d = [n for n in names if z[n].ndim == 4]
    if len(four_d) != 1:
        raise ValueError(f"no 'frames' array (and not exactly one 4-d array among {names})")
    return four_d[0]


def _npz_memmap_spec(path: Path, key: str) -> tuple[int, tuple[int, ...], np.dtype] | None:
    """(offset, shape, dtype) of an uncompressed C-order array in an ``.npz``, to memory-map it; else None."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(f"{key}.npy")
        if info.compress_type != zipfile.ZIP_STORED:
            return None
        with zf.open(info) as f:
            version = np.lib.format.read_magic(f)
            fmt = np.lib.format
            read_header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            header_len = f.tell()
    if fortran or dtype.hasobject:
        return None
    with open(path, "rb") as raw:  # data start = local header + name + extra + npy header
        raw.seek(info.header_offset)
        local = raw.read(30)
        name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
    return info.header_offset + 30 + name_len + extra_len + header_len, tuple(shape), dtype


def _as_frames(array: np.ndarray, size: int) -> np.ndarray:
    """Validate a frames array and bring it to (T, size, size, 3) uint8 (channel-first is transposed)."""
    if array.ndim != 4 or 3 not in (array.shape[1], array.shape[-1]):
        raise ValueError(f"frames must be (T, H, W, 3) or (T, 3, H, W), got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"frames must be uint8, got {array.dtype}")
    if array.shape[-1] != 3:
        array = array.transpose(0, 2, 3, 1)
    if array.shape[1:] != (size, size, 3):
        array = np.stack([to_square(f, size) for f in array])
    return np.asarray(array)


@dataclass
class VideoInfo:
    """One video of a :class:`VideoFolder`.

    :param path: the file.
    :param length: frames T.
    :param task: task name when known (manifest or ``.npz`` metadata).
    :param camera: camera name when known.
    :param rollout: id shared by all views of one episode (the split keeps them together).
    """

    path: Path
    length: int
    task: str | None = None
    camera: str | None = None
    rollout: str = ""
    memmap: tuple[int, tuple[int, ...], np.dtype] | None = field(default=None, repr=False)
    key: str = field(default="frames", repr=False)


class VideoFolder:
    """The videos under ``root`` (searched recursively): ``.npz`` episodes and ``.mp4``/``.avi``/``.webm``.

    Files that cannot be read, hold no frames or fewer than ``min_length`` are skipped with a warning that
    names them; a folder with no usable video raises ``FileNotFoundError`` naming the folder and the
    ``vmbrl3 collect`` command.

    :param root: the folder.
    :param image_size: frames come out (image_size, image_size, 3) uint8.
    :param min_length: shortest video kept.
    :param cache_bytes: decoded (non-memory-mappable) videos are kept in RAM when they all fit in this
        many bytes, else in a per-process LRU cache of this size.
    """

    def __init__(self, root: str | Path, image_size: int = 64, min_length: int = 1, cache_bytes: int = 2 << 30):
        self.root, self.image_size, self.cache_bytes = Path(root), image_size, cache_bytes
        if not self.root.is_dir():
            raise FileNotFoundError(f"video folder {self.root} does not exist; make one with: {COLLECT_HINT}")
        manifest = self.root / MANIFEST
        self.manifest: dict[str, Any] = json.loads(manifest.read_text()) if manifest.is_file() else {}
        known = {e["file"]: e for e in self.manifest.get("episodes", [])}
        files = sorted(
            p for p in self.root.rglob("*")
            if p.suffix.lower() in (".npz", *VIDEO_EXTENSIONS) and not p.name.startswith(".") and p.is_file()
        )
        self.videos: list[VideoInfo] = []
        self._decoded: dict[int, np.ndarray] = {}
        skipped: list[str] = []
        for path in files:
            try:
                info, frames = self._index(path, known.get(str(path.relative_to(self.root))))
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
                skipped.append(f"{path} ({err})")
                continue
            if info.length < min_length:
                skipped.append(f"{path} ({info.length} frames, fewer than {min_length})")
                continue
            if frames is not None:
                self._decoded[len(self.videos)] = frames
            self.videos.append(info)
        gone = sorted(set(known) - {str(p.relative_to(self.root)) for p in files})
        if gone:
            skipped.append(f"{len(gone)} file(s) listed in {MANIFEST} but missing: {', '.join(gone[:5])}")
        if skipped:
            warnings.warn(f"skipped unusable or missing videos in {self.root}: " + "; ".join(skipped), stacklevel=2)
        if not self.videos:
            raise FileNotFoundError(
                f"no usable videos (.npz, {', '.join(VIDEO_EXTENSIONS)}) in {self.root}; "
                f"make some with: {COLLECT_HINT}"
            )
        if sum(a.nbytes for a in self._decoded.values()) > cache_bytes:
            self._decoded = {}
        self._lru: OrderedDict[int, np.ndarray] = OrderedDict()
        self._maps: dict[int, np.ndarray] = {}
        self.offsets = np.concatenate([[0], np.cumsum([v.length for v in self.videos])])

    def _index(self, path: Path, entry: dict[str, Any] | None) -> tuple[VideoInfo, np.ndarray | None]:
        """Read a file's length and metadata; returns the decoded frames when they had to be decoded."""
        rel = str(path.relative_to(self.root))
        if path.suffix.lower() != ".npz":
            frames = decode_video(path, self.image_size)
            return VideoInfo(path, len(frames), rollout=rel), frames
        key = _npz_frames_key(path)
        spec = _npz_memmap_spec(path, key)
        frames = None
        if spec is None or spec[2] != np.uint8 or spec[1][1:] != (self.image_size, self.image_size, 3):
            with np.load(path, allow_pickle=False) as z:
                frames = _as_frames(z[key], self.image_size)
            spec, length = None, len(frames)
        else:
            length = spec[1][0]
        if entry is None:
            entry = episode_entry(path) or {}
        info = VideoInfo(path, length, entry.get("task"), entry.get("camera"), entry.get("rollout") or rel, spec, key)
        return info, frames

    def __len__(self) -> int:
        return len(self.videos)

    @property
    def num_frames(self) -> int:
        """Frames of all videos together."""
        return int(self.offsets[-1])

    def frames(self, index: int) -> np.ndarray:
        """All frames of video ``index``: (T, H, W, 3) uint8 (read-only; a memory map for ``.npz``)."""
        if index in self._decoded:
            return self._decoded[index]
        video = self.videos[index]
        if video.memmap is not None:
            if index not in self._maps:
                offset, shape, dtype = video.memmap
                self._maps[index] = np.memmap(video.path, dtype, "r", offset=offset, shape=shape)
            return self._maps[index]
        if index in self._lru:
            self._lru.move_to_end(index)
            return self._lru[index]
        if video.path.suffix.lower() == ".npz":
            with np.load(video.path, allow_pickle=False) as z:
                frames = _as_frames(z[video.key], self.image_size)
        else:
            frames = decode_video(video.path, self.image_size)
        self._lru[index] = frames
        while len(self._lru) > 1 and sum(a.nbytes for a in self._lru.values()) > self.cache_bytes:
            self._lru.popitem(last=False)
        return frames

    def __getstate__(self) -> dict[str, Any]:
        """Pickled for spawned DataLoader workers: memory maps and the LRU cache are reopened there."""
        return {**self.__dict__, "_maps": {}, "_lru": OrderedDict()}

    def split(self, val_fraction: float = 0.05, seed: int = 0) -> tuple[list[int], list[int]]:
        """(train, validation) video indices, holding out about ``val_fraction`` of the rollouts (at least
        one when there are two or more; none when there is a single rollout)."""
        rollouts = sorted({v.rollout for v in self.videos})
        order = np.random.default_rng(seed).permutation(len(rollouts))
        n_val = 0 if len(rollouts) < 2 or val_fraction <= 0 else max(1, round(val_fraction * len(rollouts)))
        held = {rollouts[i] for i in order[:n_val]}
        train = [i for i, v in enumerate(self.videos) if v.rollout not in held]
        val = [i for i, v in enumerate(self.videos) if v.rollout in held]
        return train, val

    def describe(self, indices: Sequence[int] | None = None) -> dict[str, Any]:
        """What these videos are (for checkpoint info): folder, counts, tasks, cameras, held-out tasks."""
        indices = range(len(self.videos)) if indices is None else indices
        videos = [self.videos[i] for i in indices]
        return {
            "folder": str(self.root), "source": self.manifest.get("source", "videos"), "videos": len(videos),
            "frames": int(sum(v.length for v in videos)),
            "tasks": sorted({v.task for v in videos if v.task}),
            "cameras": sorted({v.camera for v in videos if v.camera}),
            "held_out_tasks": list(self.manifest.get("held_out_tasks", [])),
        }


class SequenceDataset(Dataset):
    """Every window of ``seq_len`` consecutive frames inside one video: item k -> (T, 3, H, W) uint8.

    Videos shorter than ``seq_len`` are skipped with a warning naming them; ValueError if none is long enough.

    :param folder: the videos.
    :param seq_len: T.
    :param indices: which videos (default all).
    """

    def __init__(self, folder: VideoFolder, seq_len: int, indices: Sequence[int] | None = None) -> None:
        self.folder, self.seq_len = folder, seq_len
        indices = list(range(len(folder)) if indices is None else indices)
        short = [i for i in indices if folder.videos[i].length < seq_len]
        if short:
            names = ", ".join(str(folder.videos[i].path) for i in short[:5]) + (" ..." if len(short) > 5 else "")
            warnings.warn(f"skipped {len(short)} video(s) shorter than seq_len={seq_len}: {names}", stacklevel=2)
        self.indices = [i for i in indices if folder.videos[i].length >= seq_len]
        if not self.indices:
            raise ValueError(f"no video in {folder.root} has {seq_len} frames (seq_len); use a shorter --seq-len")
        windows = [folder.videos[i].length - seq_len + 1 for i in self.indices]
        self.starts = np.concatenate([[0], np.cumsum(windows)])

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, item: int) -> tuple[int, int]:
        """(video index in the folder, first frame) of window ``item``."""
        if not 0 <= item < len(self):
            raise IndexError(item)
        j = int(np.searchsorted(self.starts, item, side="right")) - 1
        return self.indices[j], item - int(self.starts[j])

    def __getitem__(self, item: int) -> torch.Tensor:
        video, t = self.locate(item)
        window = np.array(self.folder.frames(video)[t : t + self.seq_len])
        return torch.from_numpy(window).permute(0, 3, 1, 2)


# ------------------------------------------------------------------------------------------------------ CLI


class FrameDataset(SequenceDataset):
    """Every frame of the chosen videos: item k -> (3, H, W) uint8 tensor (windows of one frame).

    :param folder: the videos.
    :param indices: which videos (default all), e.g. one side of :meth:`VideoFolder.split`.
    """

    def __init__(self, folder: VideoFolder, indices: Sequence[int] | None = None) -> None:
        super().__init__(folder, 1, indices)

    def __getitem__(self, item: int) -> torch.Tensor:
        return super().__getitem__(item)[0]


__all__ = ["FrameDataset", "SequenceDataset", "VideoFolder", "VideoInfo", "decode_video", "to_square"]
