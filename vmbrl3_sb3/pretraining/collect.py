"""Collect pre-training videos (``vmbrl3 collect``); :mod:`vmbrl3_sb3.pretraining.data` reads them back.

Collection writes one ``.npz`` per episode and camera (``frames`` (T, H, W, 3) uint8, plus ``actions``,
``rewards``, ``success`` and the episode's ``task``/``camera``/``seed``) and a ``manifest.json`` that lists
them. Both are written atomically, the manifest after every episode, so an interrupted collection picks
up where it stopped when run again.

- Meta-world: the scripted expert policies of all v3 tasks, with Gaussian action noise, or exploratory
  (smoothed-random) and random actions, seen from several cameras. The extra cameras are rendered from the
  same physics with the env's own renderer class, so
  every view is exactly what the agent would see through ``wrappers.MetaWorldPixelEnv(camera=...)``.
- DMC: random, smoothed-random (Ornstein-Uhlenbeck) or sinusoidal actions.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vmbrl3_sb3.common.io import atomic_save_npz, atomic_write_bytes
from vmbrl3_sb3.pretraining.data import FORMAT, MANIFEST, episode_entry

DEFAULT_CAMERAS = ("corner", "corner2", "corner3")
DMC_POLICIES = ("random", "smooth", "sine", "mixed")
#: Meta-world policies: the task's scripted expert (plus ``noise``), smoothed-random (exploratory) or uniform
#: random actions, or ``mixed``: episode k of a task uses ``("expert", "smooth", "random")[k % 3]``.
METAWORLD_POLICIES = ("expert", "smooth", "random", "mixed")
#: Collection settings that change what an episode looks like: a rerun into the same folder must match them.
EPISODE_KEYS = ("source", "image_size", "action_repeat", "max_frames", "noise", "policy", "seed")


def episode_seed(seed: int, task: str, episode: int) -> int:
    """Seed of one rollout, from the collection seed, the task name and the episode index (stable under
    changes of the task list)."""
    return int(np.random.SeedSequence([seed, zlib.crc32(task.encode()), episode]).generate_state(1)[0] >> 1)


def episode_policy(source: str, policy: str, episode: int) -> str:
    """The policy that played episode ``episode`` of a ``source`` (``dmc`` or ``metaworld``) collection made with
    ``--policy policy``: ``mixed`` cycles by episode through the first three of :data:`DMC_POLICIES` or
    :data:`METAWORLD_POLICIES`."""
    policies = DMC_POLICIES if source == "dmc" else METAWORLD_POLICIES
    return policies[episode % 3] if policy == "mixed" else policy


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
                                     "held_out_tasks": [], "episodes": []}
        if self.path.is_file():
            old = json.loads(self.path.read_text())
            wrong = [f"{k}: {old.get(k)!r} there, {settings.get(k)!r} now" for k in EPISODE_KEYS
                     if old.get(k) != settings.get(k)]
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
    )
    return {
        "file": job.files[camera].name, "task": job.task, "camera": camera, "length": len(frames), "seed": job.seed,
        "episode": job.episode, "rollout": rollout, "success": None if success is None else bool(success.any()),
    }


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
                entry = episode_entry(path)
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
    """Runs episodes of ``policy`` (see :data:`METAWORLD_POLICIES`) and renders them from every camera.

    One env per task is kept between its episodes (making one takes about a second); the first camera is the
    env's own observation, the others are rendered from the same physics by the same renderer class.
    """

    def __init__(self, cameras: Sequence[str], size: int, action_repeat: int, max_frames: int, noise: float,
                 policy: str = "expert"):
        self.cameras, self.size, self.action_repeat, self.max_frames, self.noise = (
            list(cameras), size, action_repeat, max_frames, noise)
        self.policy = policy
        self.task: str | None = None
        self.env: Any = None
        self.extra: list[Any] = []

    def _open(self, task: str) -> None:
        import wrappers
        from wrappers.rendering import FrameRenderer

        self.close()
        self.env = wrappers.MetaWorldPixelEnv(task, size=self.size, camera=self.cameras[0], fast_render=True,
                                              action_repeat=self.action_repeat, time_limit=self.max_frames)
        self.extra = [FrameRenderer(self.env.model, self.size, c, fast=True) for c in self.cameras[1:]]
        self.task = task

    def __call__(self, job: _Job) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        from metaworld.policies import ENV_POLICY_MAP

        if job.task != self.task:
            self._open(job.task)
        env, expert = self.env, ENV_POLICY_MAP[f"{job.task}-v3"]()
        kind = episode_policy("metaworld", self.policy, job.episode)
        rng = np.random.default_rng(job.seed)
        dim = env.action_space.shape[0]
        plan = None if kind == "expert" else scripted_actions(kind, -(-self.max_frames // self.action_repeat), dim, rng)
        obs, info = env.reset(seed=job.seed)
        views = [[obs], *([r.render(env.data)] for r in self.extra)]
        actions, rewards, success = [], [], []
        done = False
        while not done:
            if plan is None:
                action = expert.get_action(info["state"]) + self.noise * rng.standard_normal(dim)
            else:
                action = plan[len(actions)]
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
    policy: str = "expert",
) -> dict[str, float]:
    """Render Meta-world episodes into ``out`` (one ``.npz`` per episode and camera).

    :param tasks: task names without ``-v3`` (default: all 50 v3 tasks), minus ``exclude``.
    :param exclude: tasks to leave out; recorded as ``held_out_tasks`` in the manifest.
    :param cameras: Meta-world camera names (``corner``, ``corner2``, ``corner3``, ``corner4``, ``topview``, ...).
    :param noise: std of the Gaussian noise added to the expert's actions (then clipped to [-1, 1]).
    :param policy: one of :data:`METAWORLD_POLICIES`; ``smooth`` and ``random`` are :func:`scripted_actions`.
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
    if policy not in METAWORLD_POLICIES:
        raise ValueError(f"unknown Meta-world policy {policy!r}; choose one of {METAWORLD_POLICIES}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"source": "metaworld", "image_size": size, "action_repeat": action_repeat,
                "max_frames": max_frames, "noise": noise, "policy": policy, "seed": seed}
    manifest = Manifest(out, settings)
    manifest.extend("tasks", tasks)
    manifest.extend("cameras", cameras)
    manifest.extend("held_out_tasks", [t for t in exclude if t not in manifest.data["tasks"]])
    jobs = _jobs(out, tasks, cameras, episodes_per_task, seed)
    recorder = _MetaWorldRecorder(cameras, size, action_repeat, max_frames, noise, policy)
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
    raise ValueError(f"unknown scripted policy {kind!r}; choose one of random, smooth, sine")


def _dmc_rollout(
    job: _Job, policy: str, size: int, camera: int | None, action_repeat: int, max_frames: int
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, None]]:
    import wrappers

    domain, task = job.task.split("-", 1)
    env = wrappers.DMCPixelEnv(domain, task, size=size, camera=camera, action_repeat=action_repeat,
                               time_limit=max_frames)
    try:
        rng = np.random.default_rng(job.seed)
        kind = episode_policy("dmc", policy, job.episode)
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
                "noise": None, "policy": policy, "seed": seed}
    manifest = Manifest(out, settings)
    cam = "default" if camera is None else f"cam{camera}"
    manifest.extend("tasks", tasks)
    manifest.extend("cameras", [cam])
    jobs = _jobs(out, tasks, [cam], episodes_per_task, seed)
    rollout = lambda job: _dmc_rollout(job, policy, size, camera, action_repeat, max_frames)  # noqa: E731
    return _run_jobs(manifest, jobs, rollout, "collect dmc", progress)


# -------------------------------------------------------------------------------------------------- reading


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def add_collect_arguments(subparsers: argparse._SubParsersAction | argparse.ArgumentParser) -> None:
    """Add the ``metaworld`` and ``dmc`` collection commands (``args.source``) to ``subparsers``, or to the
    subparsers of an ``ArgumentParser`` (e.g. the ``collect`` command's)."""
    if isinstance(subparsers, argparse.ArgumentParser):
        subparsers = subparsers.add_subparsers(dest="source", required=True)
    mw = subparsers.add_parser("metaworld", help="Meta-world videos from several cameras")
    mw.add_argument("--tasks", default="all", help="comma-separated v3 tasks without -v3, or 'all'")
    mw.add_argument("--exclude", default="", help="tasks to leave out (recorded as held out)")
    mw.add_argument("--cameras", default=",".join(DEFAULT_CAMERAS), help="comma-separated camera names")
    mw.add_argument("--episodes-per-task", type=int, default=2)
    mw.add_argument("--noise", type=float, default=0.1, help="std of Gaussian noise on the expert's actions")
    mw.add_argument("--policy", choices=METAWORLD_POLICIES, default="expert",
                    help="expert (scripted, plus --noise), smooth (exploratory), random, or mixed (by episode)")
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
              "max_frames": args.max_frames, "progress": not args.no_progress}
    if args.source == "metaworld":
        tasks = None if args.tasks == "all" else _names(args.tasks)
        stats = collect_metaworld(args.out, tasks, _names(args.exclude), _names(args.cameras),
                                  args.episodes_per_task, args.noise, policy=args.policy, **common)
    else:
        stats = collect_dmc(args.out, _names(args.tasks), args.episodes_per_task, args.policy, args.camera, **common)
    rate = stats["frames"] / max(stats["seconds"], 1e-9)
    print(f"collected {stats['episodes']} episode(s), {stats['frames']} frames in {stats['seconds']:.0f} s "
          f"({rate:.0f} frames/s) into {args.out}")
    return stats


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m vmbrl3_sb3.pretraining.collect {metaworld,dmc} ...`` (the same as ``vmbrl3 collect``)."""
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
    "add_collect_arguments", "collect_dmc", "collect_metaworld", "episode_seed", "run_collect", "scripted_actions",
]
