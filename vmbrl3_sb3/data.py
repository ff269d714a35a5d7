"""Pre-training videos: collect them (``vmbrl3 collect``) and read them back as datasets.

Collection writes one ``.npz`` per episode and camera (``frames`` (T, H, W, 3) uint8, plus ``actions``,
``rewards``, ``success`` and the episode's ``task``/``camera``/``seed``) and a ``manifest.json`` that lists
them. Both are written atomically, the manifest after every episode, so an interrupted collection picks
up where it stopped when run again.

- Meta-world: the scripted expert policies of all v3 tasks, with Gaussian action noise, seen from several
  cameras. The extra cameras are rendered from the same physics with the env's own renderer class, so
  every view is exactly what the agent would see through ``wrappers.MetaWorldPixelEnv(camera=...)``.
- DMC: random, smoothed-random (Ornstein-Uhlenbeck) or sinusoidal actions.

Reading: :class:`VideoFolder` indexes a folder of ``.npz`` episodes and/or ``.mp4``/``.avi``/``.webm`` files
(OpenCV, centre-cropped to a square and resized with ``INTER_AREA``). Uncompressed ``.npz`` frames are
memory-mapped (the OS page cache shares them between DataLoader workers); other files are decoded whole,
kept in RAM when they fit in ``cache_bytes``, else in a per-process LRU cache of that size.
:class:`FrameDataset` yields single frames (3, H, W) for stage 1, :class:`SequenceDataset` windows
(T, 3, H, W) for stage 2, both uint8. :meth:`VideoFolder.split` holds out whole rollouts (all cameras of
one episode together), deterministically from a seed.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from vmbrl3_sb3.io import atomic_save_npz, atomic_write_bytes

MANIFEST = "manifest.json"
FORMAT = "vmbrl3-videos-1"
VIDEO_EXTENSIONS = (".mp4", ".avi", ".webm")
DEFAULT_CAMERAS = ("corner", "corner2", "corner3")
DMC_POLICIES = ("random", "smooth", "sine", "mixed")
#: Collection settings that change what an episode looks like: a rerun into the same folder must match them.
EPISODE_KEYS = ("source", "image_size", "action_repeat", "max_frames", "noise", "policy", "seed")
COLLECT_HINT = "vmbrl3 collect metaworld --out DIR (or vmbrl3 collect dmc --out DIR --tasks cheetah-run,...)"


# ----------------------------------------------------------------------------------------------- collection


def episode_seed(seed: int, task: str, episode: int) -> int:
    """Seed of one rollout, from the collection seed, the task name and the episode index (stable under
    changes of the task list)."""
    return int(np.random.SeedSequence([seed, zlib.crc32(task.encode()), episode]).generate_state(1)[0] >> 1)


def episode_file(task: str, camera: str, episode: int) -> str:
    return f"{task}__{camera}__{episode:04d}.npz"


class Manifest:
    """``manifest.json`` of a collection folder: settings, held-out tasks and one entry per episode file.

    :param folder: the collection folder.
    :param settings: the :data:`EPISODE_KEYS` values of this run; an existing manifest must agree.
    """

    def __init__(self, folder: Path, settings: dict[str, Any]) -> None:
        self.path = folder / MANIFEST
        self.data: dict[str, Any] = {"format": FORMAT, **settings, "tasks": [], "cameras": [],
                                     "held_out_tasks": [], "episodes": []}  # fmt: skip
        if self.path.is_file():
            old = json.loads(self.path.read_text())
            wrong = [f"{k}: {old.get(k)!r} there, {settings.get(k)!r} now" for k in EPISODE_KEYS
                     if old.get(k) != settings.get(k)]  # fmt: skip
            if wrong:
                raise ValueError(
                    f"{folder} holds a collection made with other settings ({'; '.join(wrong)}). "
                    "Use another --out folder, or the same settings to extend it."
                )
            self.data.update(old)
        self.entries: dict[str, dict[str, Any]] = {e["file"]: e for e in self.data["episodes"]}

    def extend(self, key: str, values: Sequence[str]) -> None:
        """Add ``values`` to the list ``key`` (tasks, cameras, held_out_tasks), keeping order."""
        self.data[key] = list(dict.fromkeys([*self.data[key], *values]))

    def add(self, entry: dict[str, Any]) -> None:
        self.entries[entry["file"]] = entry

    def save(self) -> None:
        self.data["episodes"] = sorted(self.entries.values(), key=lambda e: e["file"])
        atomic_write_bytes(self.path, (json.dumps(self.data, indent=1) + "\n").encode())


def _entry_from_file(path: Path) -> dict[str, Any] | None:
    """The manifest entry of an episode file written by a run that stopped before updating the manifest."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {
                "file": path.name, "task": str(z["task"]), "camera": str(z["camera"]), "length": len(z["frames"]),
                "seed": int(z["seed"]), "episode": int(z["episode"]), "rollout": str(z["rollout"]),
                "success": bool(z["success"].any()) if "success" in z and len(z["success"]) else None,
            }  # fmt: skip
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


@dataclass
class _Job:
    task: str
    episode: int
    seed: int
    files: dict[str, Path]  # camera -> episode file


def _jobs(out: Path, tasks: Sequence[str], cameras: Sequence[str], episodes: int, seed: int) -> list[_Job]:
    return [
        _Job(t, e, episode_seed(seed, t, e), {c: out / episode_file(t, c, e) for c in cameras})
        for t in tasks
        for e in range(episodes)
    ]


def _save_episode(
    job: _Job, camera: str, frames: np.ndarray, actions: np.ndarray, rewards: np.ndarray, success: np.ndarray | None
) -> dict[str, Any]:
    """Write one camera's episode atomically and return its manifest entry."""
    rollout = f"{job.task}/{job.episode:04d}"
    extra = {} if success is None else {"success": success}
    atomic_save_npz(
        job.files[camera], frames=frames, actions=actions.astype(np.float32), rewards=rewards.astype(np.float32),
        task=np.array(job.task), camera=np.array(camera), seed=np.array(job.seed, np.int64),
        episode=np.array(job.episode, np.int64), rollout=np.array(rollout), **extra,
    )  # fmt: skip
    return {
        "file": job.files[camera].name, "task": job.task, "camera": camera, "length": len(frames), "seed": job.seed,
        "episode": job.episode, "rollout": rollout, "success": None if success is None else bool(success.any()),
    }  # fmt: skip


def _run_jobs(
    manifest: Manifest,
    jobs: list[_Job],
    rollout: Callable[[_Job], dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]]],
    desc: str,
    progress: bool,
) -> dict[str, float]:
    """Run the rollouts not yet on disk, saving each camera's file and the manifest as they finish."""
    from tqdm.auto import tqdm

    todo = []
    for job in jobs:
        for path in job.files.values():
            if not path.is_file():  # listed but gone: redo it
                manifest.entries.pop(path.name, None)
            elif path.name not in manifest.entries:  # written just before an interruption, not yet listed
                entry = _entry_from_file(path)
                if entry is not None:
                    manifest.add(entry)
        if any(path.name not in manifest.entries for path in job.files.values()):
            todo.append(job)
    manifest.save()
    frames = 0
    start = time.perf_counter()
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc, unit="ep", disable=not progress)
    for job in todo:
        for camera, (obs, actions, rewards, success) in rollout(job).items():
            manifest.add(_save_episode(job, camera, obs, actions, rewards, success))
            frames += len(obs)
        manifest.save()
        elapsed = time.perf_counter() - start
        bar.set_postfix(frames_per_s=f"{frames / elapsed:.0f}")
        bar.update()
    bar.close()
    elapsed = time.perf_counter() - start
    return {"episodes": len(todo), "frames": frames, "seconds": elapsed}


class _MetaWorldRecorder:
    """Runs expert episodes (with Gaussian action noise) and renders them from every camera.

    One env per task is kept between its episodes (making one takes about a second); the first camera is the
    env's own observation, the others are rendered from the same physics by the same renderer class.
    """

    def __init__(self, cameras: Sequence[str], size: int, action_repeat: int, max_frames: int, noise: float):
        self.cameras, self.size, self.action_repeat, self.max_frames, self.noise = (
            list(cameras), size, action_repeat, max_frames, noise)  # fmt: skip
        self.task: str | None = None
        self.env: Any = None
        self.extra: list[Any] = []

    def _open(self, task: str) -> None:
        import wrappers
        from wrappers.rendering import FrameRenderer

        self.close()
        self.env = wrappers.MetaWorldPixelEnv(task, size=self.size, camera=self.cameras[0], fast_render=True,
                                              action_repeat=self.action_repeat, time_limit=self.max_frames)  # fmt: skip
        self.extra = [FrameRenderer(self.env.model, self.size, c, fast=True) for c in self.cameras[1:]]
        self.task = task

    def __call__(self, job: _Job) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        from metaworld.policies import ENV_POLICY_MAP

        if job.task != self.task:
            self._open(job.task)
        env, policy = self.env, ENV_POLICY_MAP[f"{job.task}-v3"]()
        rng = np.random.default_rng(job.seed)
        obs, info = env.reset(seed=job.seed)
        views = [[obs], *([r.render(env.data)] for r in self.extra)]
        actions, rewards, success = [], [], []
        done = False
        while not done:
            action = policy.get_action(info["state"]) + self.noise * rng.standard_normal(env.action_space.shape)
            action = np.clip(action, -1.0, 1.0).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            views[0].append(obs)
            for view, renderer in zip(views[1:], self.extra, strict=True):
                view.append(renderer.render(env.data))
            actions.append(action)
            rewards.append(reward)
            success.append(info["success"])
            done = terminated or truncated
        arrays = (np.asarray(actions), np.asarray(rewards), np.asarray(success, bool))
        return {camera: (np.stack(view), *arrays) for camera, view in zip(self.cameras, views, strict=True)}

    def close(self) -> None:
        for renderer in self.extra:
            renderer.close()
        if self.env is not None:
            self.env.close()
        self.env, self.extra, self.task = None, [], None


def collect_metaworld(
    out: str | Path,
    tasks: Sequence[str] | None = None,
    exclude: Sequence[str] = (),
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    episodes_per_task: int = 2,
    noise: float = 0.1,
    seed: int = 0,
    size: int = 64,
    action_repeat: int = 2,
    max_frames: int = 500,
    progress: bool = True,
) -> dict[str, float]:
    """Render Meta-world expert episodes into ``out`` (one ``.npz`` per episode and camera).

    :param tasks: task names without ``-v3`` (default: all 50 v3 tasks), minus ``exclude``.
    :param exclude: tasks to leave out; recorded as ``held_out_tasks`` in the manifest.
    :param cameras: Meta-world camera names (``corner``, ``corner2``, ``corner3``, ``corner4``, ``topview``, ...).
    :param noise: std of the Gaussian noise added to the expert's actions (then clipped to [-1, 1]).
    :param max_frames: simulator frames per episode (500 is Meta-world's); an episode has
        ``max_frames / action_repeat + 1`` video frames, the reset frame included.
    :return: what this call did: ``episodes`` (rollouts run), ``frames`` (written, all cameras), ``seconds``.
    """
    import wrappers

    tasks = list(wrappers.METAWORLD_TASKS if tasks is None else tasks)
    unknown = sorted(set(tasks) - set(wrappers.METAWORLD_TASKS) | set(exclude) - set(wrappers.METAWORLD_TASKS))
    if unknown:
        raise ValueError(f"unknown Meta-world tasks {unknown}; valid: {wrappers.METAWORLD_TASKS}")
    tasks = [t for t in tasks if t not in set(exclude)]
    if not tasks or not cameras or episodes_per_task < 1:
        raise ValueError("need at least one task, one camera and one episode per task")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"source": "metaworld", "image_size": size, "action_repeat": action_repeat,
                "max_frames": max_frames, "noise": noise, "policy": "expert", "seed": seed}  # fmt: skip
    manifest = Manifest(out, settings)
    manifest.extend("tasks", tasks)
    manifest.extend("cameras", cameras)
    manifest.extend("held_out_tasks", [t for t in exclude if t not in manifest.data["tasks"]])
    jobs = _jobs(out, tasks, cameras, episodes_per_task, seed)
    recorder = _MetaWorldRecorder(cameras, size, action_repeat, max_frames, noise)
    try:
        return _run_jobs(manifest, jobs, recorder, "collect metaworld", progress)
    finally:
        recorder.close()


def scripted_actions(kind: str, steps: int, dim: int, rng: np.random.Generator) -> np.ndarray:
    """Open-loop action sequences in [-1, 1] for DMC rollouts: (steps, dim) float32.

    ``random``: uniform; ``smooth``: Ornstein-Uhlenbeck (a <- 0.85 a + 0.5 N(0, 1), clipped);
    ``sine``: per-dimension sinusoids, random period (10-60 steps), phase and amplitude (0.5-1).
    """
    if kind == "random":
        return rng.uniform(-1, 1, (steps, dim)).astype(np.float32)
    if kind == "smooth":
        out, a = np.empty((steps, dim), np.float32), rng.uniform(-1, 1, dim)
        for t in range(steps):
            a = np.clip(0.85 * a + 0.5 * rng.standard_normal(dim), -1, 1)
            out[t] = a
        return out
    if kind == "sine":
        period, phase, amp = rng.uniform(10, 60, dim), rng.uniform(0, 2 * np.pi, dim), rng.uniform(0.5, 1, dim)
        t = np.arange(steps)[:, None]
        return (amp * np.sin(2 * np.pi * t / period + phase)).astype(np.float32)
    raise ValueError(f"unknown DMC policy {kind!r}; choose one of {DMC_POLICIES}")


def _dmc_rollout(
    job: _Job, policy: str, size: int, camera: int | None, action_repeat: int, max_frames: int
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, None]]:
    import wrappers

    domain, task = job.task.split("-", 1)
    env = wrappers.DMCPixelEnv(domain, task, size=size, camera=camera, action_repeat=action_repeat,
                               time_limit=max_frames)  # fmt: skip
    try:
        rng = np.random.default_rng(job.seed)
        kind = DMC_POLICIES[job.episode % 3] if policy == "mixed" else policy
        steps = -(-max_frames // action_repeat)
        plan = scripted_actions(kind, steps, env.action_space.shape[0], rng)
        obs, _ = env.reset(seed=job.seed)
        frames, rewards = [obs], []
        for action in plan:
            obs, reward, terminated, truncated, _ = env.step(action)
            frames.append(obs)
            rewards.append(reward)
            if terminated or truncated:
                break
    finally:
        env.close()
    camera_name = next(iter(job.files))
    return {camera_name: (np.stack(frames), plan[: len(rewards)], np.asarray(rewards), None)}


def collect_dmc(
    out: str | Path,
    tasks: Sequence[str],
    episodes_per_task: int = 10,
    policy: str = "mixed",
    camera: int | None = None,
    seed: int = 0,
    size: int = 64,
    action_repeat: int = 2,
    max_frames: int = 1000,
    progress: bool = True,
) -> dict[str, float]:
    """Render DMC episodes of scripted actions into ``out`` (one ``.npz`` each).

    :param tasks: ``domain-task`` names, e.g. ``["cheetah-run", "walker-walk"]``.
    :param policy: one of :data:`DMC_POLICIES` (see :func:`scripted_actions`); ``mixed`` cycles through
        random, smooth and sine by episode.
    :param camera: camera id; None is the domain's default (2 for quadruped, else 0).
    :return: ``episodes``, ``frames``, ``seconds`` of this call.
    """
    if policy not in DMC_POLICIES:
        raise ValueError(f"unknown DMC policy {policy!r}; choose one of {DMC_POLICIES}")
    bad = [t for t in tasks if "-" not in t]
    if bad or not tasks or episodes_per_task < 1:
        raise ValueError(f"DMC tasks are 'domain-task' names such as cheetah-run (got {list(tasks)})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"source": "dmc", "image_size": size, "action_repeat": action_repeat, "max_frames": max_frames,
                "noise": None, "policy": policy, "seed": seed}  # fmt: skip
    manifest = Manifest(out, settings)
    cam = "default" if camera is None else f"cam{camera}"
    manifest.extend("tasks", tasks)
    manifest.extend("cameras", [cam])
    jobs = _jobs(out, tasks, [cam], episodes_per_task, seed)
    rollout = lambda job: _dmc_rollout(job, policy, size, camera, action_repeat, max_frames)  # noqa: E731
    return _run_jobs(manifest, jobs, rollout, "collect dmc", progress)


# -------------------------------------------------------------------------------------------------- reading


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
        )  # fmt: skip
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
            entry = _entry_from_file(path) or {}
        info = VideoInfo(path, length, entry.get("task"), entry.get("camera"), entry.get("rollout") or rel, spec, key)
        return info, frames

    def __len__(self) -> int:
        return len(self.videos)

    @property
    def num_frames(self) -> int:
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
        }  # fmt: skip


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


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_collect_arguments(subparsers: argparse._SubParsersAction | argparse.ArgumentParser) -> None:
    """Add the ``metaworld`` and ``dmc`` collection commands (``args.source``) to ``subparsers``, or to the
    subparsers of an ``ArgumentParser`` (e.g. the ``collect`` command's)."""
    if isinstance(subparsers, argparse.ArgumentParser):
        subparsers = subparsers.add_subparsers(dest="source", required=True)
    mw = subparsers.add_parser("metaworld", help="Meta-world expert videos from several cameras")
    mw.add_argument("--tasks", default="all", help="comma-separated v3 tasks without -v3, or 'all'")
    mw.add_argument("--exclude", default="", help="tasks to leave out (recorded as held out)")
    mw.add_argument("--cameras", default=",".join(DEFAULT_CAMERAS), help="comma-separated camera names")
    mw.add_argument("--episodes-per-task", type=int, default=2)
    mw.add_argument("--noise", type=float, default=0.1, help="std of Gaussian action noise")
    mw.add_argument("--max-frames", type=int, default=500, help="simulator frames per episode")
    mw.set_defaults(source="metaworld")
    dmc = subparsers.add_parser("dmc", help="DMC videos of random or scripted actions")
    dmc.add_argument("--tasks", required=True, help="comma-separated domain-task names, e.g. cheetah-run")
    dmc.add_argument("--episodes-per-task", type=int, default=10)
    dmc.add_argument("--policy", choices=DMC_POLICIES, default="mixed")
    dmc.add_argument("--camera", type=int, default=None, help="camera id (default: the domain's)")
    dmc.add_argument("--max-frames", type=int, default=1000, help="simulator frames per episode")
    dmc.set_defaults(source="dmc")
    for p in (mw, dmc):
        p.add_argument("--out", required=True, help="output folder")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--size", type=int, default=64, help="frame height and width")
        p.add_argument("--action-repeat", type=int, default=2)
        p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_collect(args: argparse.Namespace) -> dict[str, float]:
    """Run the collection ``args.source`` parsed by :func:`add_collect_arguments`; prints a summary."""
    common = {"seed": args.seed, "size": args.size, "action_repeat": args.action_repeat,
              "max_frames": args.max_frames, "progress": not args.no_progress}  # fmt: skip
    if args.source == "metaworld":
        tasks = None if args.tasks == "all" else _names(args.tasks)
        stats = collect_metaworld(args.out, tasks, _names(args.exclude), _names(args.cameras),
                                  args.episodes_per_task, args.noise, **common)  # fmt: skip
    else:
        stats = collect_dmc(args.out, _names(args.tasks), args.episodes_per_task, args.policy, args.camera, **common)
    rate = stats["frames"] / max(stats["seconds"], 1e-9)
    print(f"collected {stats['episodes']} episode(s), {stats['frames']} frames in {stats['seconds']:.0f} s "
          f"({rate:.0f} frames/s) into {args.out}")  # fmt: skip
    return stats


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m vmbrl3_sb3.data {metaworld,dmc} ...`` (the same as ``vmbrl3 collect``)."""
    parser = argparse.ArgumentParser(prog="vmbrl3 collect", description="Render pre-training videos.")
    add_collect_arguments(parser)
    args = parser.parse_args(argv)
    try:
        run_collect(args)
    except ValueError as err:
        parser.exit(2, f"vmbrl3 collect: error: {err}\n")


if __name__ == "__main__":
    main()


__all__ = [
    "FrameDataset", "SequenceDataset", "VideoFolder", "VideoInfo", "add_collect_arguments", "collect_dmc",
    "collect_metaworld", "decode_video", "episode_seed", "run_collect", "scripted_actions",
]  # fmt: skip
