"""Carry a ``vmbrl3 train`` run to another machine: its newest checkpoint without the replay's frames.

A run's replay holds 12.3 kB per 64x64 frame (1.2 GB at 100k frames); the rest of a checkpoint (networks,
optimizers, RNG states) is tens of MB. Every stored frame follows from the env, its episode's reset seed
(:class:`~wrappers.episodes.SeededEpisodes`: ``(seed, env index, episode)``) and the stored actions before it,
so :func:`pack` blanks the frames of every episode the replay holds from its reset (compressed, a blank costs
nothing) and keeps an 8-byte digest of every frame; :func:`unpack` steps those episodes again from their seeded
resets with the stored actions, puts the rendered frames back and checks every reward against the stored one.
The frames are the originals wherever the simulator and its renderer repeat themselves (the digests count
them); an episode whose rewards do not repeat stops the unpack (another env, or another simulator version).

A bundle is a folder::

    carry.json     what it holds: run, env, seed, step, episodes blanked, versions and machine of the pack
    run/           the run folder's own files (config.yml, progress.csv, evaluations.npz, ...), not checkpoints/
    checkpoint/    model.zip and state.json of the newest checkpoint, replay.npz with the blanked frames
                   (compressed), digests.npz (per env, one uint64 per stored frame, in slot order)

``vmbrl3 pack RUN --out BUNDLE``, ``vmbrl3 unpack BUNDLE --run RUN``, then ``vmbrl3 train --resume RUN``.
"""

from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import json
import os
import platform
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer
from vmbrl3_sb3.app import resume
from vmbrl3_sb3.app.envs import monitored_env
from vmbrl3_sb3.app.run import Run
from vmbrl3_sb3.app.run_folder import LOCK, run_env
from vmbrl3_sb3.common.io import atomic_write_bytes
from vmbrl3_sb3.common.machine import cpu_model, package_versions

FORMAT = "vmbrl3-carry-1"
MANIFEST = "carry.json"
RUN_FILES = "run"
CHECKPOINT = "checkpoint"
DIGESTS = "digests.npz"
#: In an unpacked run folder: every unpack that made it, with its figures.
CARRIED = "carried.json"
#: The largest difference a repeated step's reward may have from the stored one (float32 rewards).
REWARD_ATOL = 1e-3
#: Packages whose versions decide whether the episodes repeat (recorded at pack, compared at unpack).
SIMULATOR_PACKAGES = ("mujoco", "dm-control", "metaworld", "gymnasium", "numpy")


def frame_digests(frames: np.ndarray) -> np.ndarray:
    """An 8-byte blake2b digest of each frame: (N, C, H, W) uint8 -> (N,) uint64."""
    return np.array([int.from_bytes(hashlib.blake2b(f.tobytes(), digest_size=8).digest(), "little")
                     for f in frames], dtype=np.uint64)


def _versions() -> dict[str, str | None]:
    return package_versions(SIMULATOR_PACKAGES)


def _machine() -> dict[str, str]:
    return {"cpu_model": cpu_model(), "node": platform.node()}


def _offsets(replay: SequenceReplayBuffer, state: dict[str, Any]) -> list[int] | None:
    """Per env, the SeededEpisodes index of the replay's episode id 0 (None when the envs were not seeded per
    episode). At an episode boundary each env has already reset into an episode the replay does not hold yet."""
    next_episodes = state.get("next_episodes")
    if next_episodes is None or len(next_episodes) != replay.n_envs:
        return None
    again = 1 if state.get("at_episode_boundary") else 0
    return [int(n) - again - int(s) for n, s in zip(next_episodes, replay.episodes_started, strict=True)]


def _replayable(replay: SequenceReplayBuffer) -> list[tuple[int, int, np.ndarray]]:
    """(env, episode id, slots in time order) of every stored episode that starts at its reset frame (the oldest
    one of a wrapped ring may not)."""
    return [(env, episode, slots) for env in range(replay.n_envs) for episode, slots in replay.stored_episodes(env)
            if replay.is_first[env, slots[0]]]


def _run_files(run_dir: Path, without: tuple[str, ...]) -> list[Path]:
    """The run folder's own files: not its checkpoints, lock, temp files or ``without`` patterns."""
    skip = (LOCK, *without)
    return sorted(p for p in run_dir.iterdir()
                  if p.is_file() and not p.name.endswith(".tmp") and not any(fnmatch.fnmatch(p.name, s) for s in skip))


@contextlib.contextmanager
def _new_folder(path: Path, flag: str) -> Iterator[Path]:
    """Build ``path`` (new, or an empty folder) in a temporary sibling, renamed onto it when the block ends well and
    removed when it fails: nothing half made is left."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ValueError(f"{flag} {path} exists and is not an empty folder: give a new one")
    partial = path.with_name(f".{path.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    try:
        yield partial
        if path.exists():
            path.rmdir()  # empty (checked before the work)
        os.replace(partial, path)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise


def pack(run_dir: str | Path, out: str | Path, without: tuple[str, ...] = ()) -> dict[str, Any]:
    """Write the bundle of ``run_dir``'s newest checkpoint into the new folder ``out``; returns its manifest.

    :param without: glob patterns of the run folder's files to leave out (e.g. ``best_model.zip``)
    """
    run, out = Run(Path(run_dir)), Path(out)
    if not run.exists():
        raise FileNotFoundError(f"{run.path} is not a vmbrl3 train run folder (it has no config.yml)")
    with _new_folder(out, "--out") as partial, run.lock():
        return _pack_into(run, partial, without)


def _pack_into(run: Run, partial: Path, without: tuple[str, ...]) -> dict[str, Any]:
    candidates, _ = run.checkpoints()
    if not candidates:
        raise ValueError(f"{run.path} has no complete checkpoint to pack: train it past its first --checkpoint-freq")
    checkpoint = candidates[0]
    state = json.loads((checkpoint / "state.json").read_text())
    replay = SequenceReplayBuffer.load(checkpoint / "replay.npz", device="cpu")
    offsets = _offsets(replay, state)
    digests = {f"env_{env}": frame_digests(replay.observations[env, :count])
               for env, count in enumerate(replay.frames_stored)}
    blanked = _replayable(replay) if offsets is not None else []
    for env, _, slots in blanked:
        replay.observations[env, slots] = 0
    target = partial / CHECKPOINT
    target.mkdir()
    for name in ("model.zip", "state.json"):
        shutil.copyfile(checkpoint / name, target / name)
    replay.save(target / "replay.npz", compress=True)
    np.savez(target / DIGESTS, **digests)
    (partial / RUN_FILES).mkdir()
    files = _run_files(run.path, without)
    for path in files:
        shutil.copyfile(path, partial / RUN_FILES / path.name)
    config = run.config()
    blank = sum(len(slots) for _, _, slots in blanked)
    manifest = {
        "format": FORMAT,
        "run": run.path.name,
        "env": config.get("env"),
        "seed": config.get("settings", {}).get("seed"),
        "num_timesteps": int(state["num_timesteps"]),
        "checkpoint": checkpoint.name,
        "offsets": offsets,
        "episodes_blanked": [[env, episode] for env, episode, _ in blanked],
        "frames": {"stored": int(replay.num_frames), "blanked": blank, "kept": int(replay.num_frames) - blank},
        "run_files": [p.name for p in files],
        "without": list(without),
        "versions": _versions(),
        "machine": _machine(),
        "packed": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    atomic_write_bytes(partial / MANIFEST, json.dumps(manifest, indent=1).encode())
    return manifest


def read_manifest(bundle: str | Path) -> dict[str, Any]:
    """A bundle's ``carry.json``; a clear error when ``bundle`` is not one."""
    path = Path(bundle) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{bundle} is not a vmbrl3 pack bundle ({path}: {err})") from err
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} manifest (format {manifest.get('format')!r}); "
                         "unpack it with the vmbrl3 version that packed it")
    return manifest


def _env_action(stored: np.ndarray, space: spaces.Space) -> np.ndarray | int:
    """What the env received for a stored action: SB3's ``unscale_action`` of the stored [-1, 1] Box action."""
    if isinstance(space, spaces.Discrete):
        return int(stored[0])
    low, high = space.low, space.high
    return low + (0.5 * (stored + 1.0) * (high - low))


def _channel_first(frames: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(N, H, W, C) env frames as the replay holds them, (N, C, H, W); channel-first envs as they are."""
    if frames.shape[1:] == shape:
        return frames
    return np.ascontiguousarray(frames.transpose(0, 3, 1, 2))


def render_episode(env: gym.Env, episode: int, actions: np.ndarray, space: spaces.Space,
                   shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Step ``env`` (a :func:`~vmbrl3_sb3.app.envs.monitored_env` with a seed) through SeededEpisodes episode
    ``episode`` with the stored ``actions`` (K, A); returns its K + 1 frames (channel-first, as stored) and its K
    rewards (float32)."""
    env.get_wrapper_attr("set_next_episode")(episode)
    obs, _ = env.reset()
    frames, rewards = [obs], []
    for t, action in enumerate(actions):
        obs, reward, terminated, truncated, _ = env.step(_env_action(action, space))
        frames.append(obs)
        rewards.append(reward)
        if (terminated or truncated) and t + 1 < len(actions):
            raise ValueError(f"episode {episode} ended after {t + 1} steps where the replay holds {len(actions)}: "
                             "the env does not repeat it")
    return _channel_first(np.stack(frames), shape), np.asarray(rewards, dtype=np.float32)


def unpack(bundle: str | Path, run_dir: str | Path, env: str | None = None,
           allow_divergence: bool = False) -> dict[str, Any]:
    """Make the new run folder ``run_dir`` from ``bundle``, its episodes' frames rendered again; returns the
    figures of the unpack (also appended to ``run_dir/carried.json``).

    :param env: the env to render with (``--env``): needed only when the run's env is an import path
    :param allow_divergence: keep an episode whose rewards do not repeat (another CPU's floating point, another
        simulator version) with the re-simulation's frames and rewards, counted in ``episodes_diverged``, instead
        of stopping: the replay then holds what the stored actions give here, not quite what the run saw
    """
    bundle, run_dir = Path(bundle), Path(run_dir)
    manifest = read_manifest(bundle)
    env_id = run_env(manifest["env"], bundle / RUN_FILES, env)
    with _new_folder(run_dir, "--run") as partial:
        return _unpack_into(bundle, manifest, env_id, partial, allow_divergence)


def _unpack_into(bundle: Path, manifest: dict[str, Any], env_id: str, partial: Path,
                 allow_divergence: bool) -> dict[str, Any]:
    started = time.monotonic()
    source = bundle / CHECKPOINT
    replay = SequenceReplayBuffer.load(source / "replay.npz", device="cpu")
    with np.load(source / DIGESTS) as data:
        digests = {name: data[name] for name in data.files}
    config = Run(bundle / RUN_FILES).config()
    env_kwargs = config.get("settings", {}).get("env_kwargs") or None
    offsets, seed = manifest["offsets"], manifest["seed"]
    blanked = {(int(e), int(i)) for e, i in manifest["episodes_blanked"]}
    envs: dict[int, gym.Env] = {}
    identical, rendered, diverged, worst = 0, 0, 0, 0.0
    try:
        for index, episode, slots in _replayable(replay):
            if (index, episode) not in blanked:
                continue
            if index not in envs:
                envs[index] = monitored_env(env_id, seed, index, env_kwargs)
            number = episode + offsets[index]
            frames, rewards = render_episode(envs[index], number, replay.actions[index, slots[1:]],
                                             replay.action_space, replay.obs_shape)
            diff = float(np.abs(rewards - replay.rewards[index, slots[1:]]).max(initial=0.0))
            if diff > REWARD_ATOL:
                if not allow_divergence:
                    raise ValueError(
                        f"{bundle}: env {index}'s episode {number} of {env_id} does not repeat (a reward differs by "
                        f"{diff:.3g} from the stored one): unpack where the simulator is as it was at pack "
                        f"({_version_text(manifest['versions'])}; packed on {manifest['machine']['cpu_model']}), or "
                        "allow the divergence (--allow-divergence) to keep the re-simulated episodes")
                replay.rewards[index, slots[1:]] = rewards
                diverged += 1
            replay.observations[index, slots] = frames
            identical += int((frame_digests(frames) == digests[f"env_{index}"][slots]).sum())
            rendered += len(slots)
            worst = max(worst, diff)
    finally:
        for made in envs.values():
            made.close()
    now = _versions()
    folder = partial / resume.CHECKPOINTS / manifest["checkpoint"]
    folder.mkdir(parents=True)
    for name in ("model.zip", "state.json"):
        shutil.copyfile(source / name, folder / name)
    replay.save(folder / "replay.npz")
    resume.write_pointer(partial, folder, int(manifest["num_timesteps"]))
    for name in manifest["run_files"]:
        shutil.copyfile(bundle / RUN_FILES / name, partial / name)
    record = {
        "bundle": str(bundle),
        "num_timesteps": int(manifest["num_timesteps"]),
        "frames_rendered": rendered,
        "frames_identical": identical,
        "frames_identical_fraction": identical / rendered if rendered else 1.0,
        "frames_kept": int(manifest["frames"]["kept"]),
        "reward_max_abs_diff": worst,
        "episodes_rendered": len(blanked),
        "episodes_diverged": diverged,
        "packed": {"machine": manifest["machine"], "versions": manifest["versions"], "time": manifest["packed"]},
        "unpacked": {"machine": _machine(),
                     "versions": now, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")},
        "versions_differ": {name: [manifest["versions"].get(name), version] for name, version in now.items()
                            if manifest["versions"].get(name) != version},
        "seconds": round(time.monotonic() - started, 1),
    }
    history_path = bundle / RUN_FILES / CARRIED
    history = json.loads(history_path.read_text()) if history_path.is_file() else []
    atomic_write_bytes(partial / CARRIED, json.dumps([*history, record], indent=1).encode())
    return record


def _version_text(versions: dict[str, str | None]) -> str:
    return ", ".join(f"{name} {version}" for name, version in versions.items() if version)


__all__ = ["CARRIED", "FORMAT", "MANIFEST", "frame_digests", "pack", "read_manifest", "render_episode", "unpack"]
