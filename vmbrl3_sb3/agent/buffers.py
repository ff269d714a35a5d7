"""Sequence replay for recurrent world models, fed by SB3's ``OffPolicyAlgorithm`` like a ``ReplayBuffer``.

Frames are stored once, Dreamer style. Step ``t`` of an episode is the tuple ``(frame_t, action_{t-1},
reward_{t-1}, is_first_t, is_terminal_t)``: the action that led to the frame and the reward received on
arriving at it; the reset frame (``t = 0``) has a zero action, zero reward and ``is_first=True``. An episode
of K agent steps occupies K + 1 frames.

Each env has its own ring of ``buffer_size // n_envs`` frames, so episodes of different envs never
interleave. Every slot carries the id of its episode (int64, increasing per env); a sampled window of T
frames lies inside one env's stored data, never crosses its write head, and has one episode id.
"""

from __future__ import annotations

import json
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import psutil
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer
from stable_baselines3.common.vec_env import VecNormalize

from vmbrl3_sb3.agent.allocator import lazy_zeros
from vmbrl3_sb3.common.bounded_zip import SmallArrays, read_array_into
from vmbrl3_sb3.common.io import atomic_save_npz

__all__ = ["SequenceBatch", "SequenceReplayBuffer"]

_FORMAT = "vmbrl3.SequenceReplayBuffer"
_VERSION = 1
_REJECTION_ROUNDS = 4
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")


class SequenceBatch(NamedTuple):
    """A batch of B windows of T consecutive frames, torch tensors on the buffer's device."""

    obs: th.Tensor  # (B, T, C, H, W) uint8
    action: th.Tensor  # (B, T, A) float32: the action that led to each frame (zero at a reset frame)
    reward: th.Tensor  # (B, T) float32: the reward received on arriving at each frame
    is_first: th.Tensor  # (B, T) bool: reset frames
    is_terminal: th.Tensor  # (B, T) bool: true terminal frames (not time-limit truncations)


def _check_observation_space(space: spaces.Space) -> None:
    """Require a channel-first uint8 image Box (C, H, W) with C in {1, 3, 4}."""
    ok = (
        isinstance(space, spaces.Box)
        and space.dtype == np.uint8
        and len(space.shape) == 3
        and space.shape[0] in (1, 3, 4)
        and space.shape[0] < min(space.shape[1:])
    )
    if not ok:
        raise ValueError(
            "SequenceReplayBuffer needs a channel-first uint8 image Box observation space of shape "
            f"(3, H, W) (SB3 wraps channel-last image envs in VecTransposeImage); got {space}"
        )


def _check_action_space(space: spaces.Space) -> None:
    if not isinstance(space, spaces.Box | spaces.Discrete):
        raise ValueError(f"SequenceReplayBuffer supports Box or Discrete action spaces; got {space}")


class SequenceReplayBuffer(BaseBuffer):
    """Replay of length-T frame windows for a recurrent world model; plugs into ``OffPolicyAlgorithm``.

    :param buffer_size: capacity in frames, over all envs; each env gets a ring of ``buffer_size // n_envs``
        (``self.buffer_size`` is that per-env capacity, as in SB3's ``ReplayBuffer``)
    :param observation_space: channel-first uint8 image Box (3, H, W)
    :param action_space: Box (stored as float32 vectors) or Discrete (stored as a float32 index)
    :param device: torch device of sampled batches
    :param n_envs: number of parallel envs
    :param optimize_memory_usage: must be False: frames are always stored once here
    :param seed: seed of the buffer's own ``np.random.Generator``; ``None`` draws one from NumPy's global
        RNG, so SB3's ``set_random_seed`` (called before the buffer is built) still fixes the samples
    """

    observation_space: spaces.Box
    observations: np.ndarray  # (n_envs, capacity, C, H, W) uint8
    actions: np.ndarray  # (n_envs, capacity, A) float32
    rewards: np.ndarray  # (n_envs, capacity) float32
    is_first: np.ndarray  # (n_envs, capacity) bool
    is_terminal: np.ndarray  # (n_envs, capacity) bool
    episode_ids: np.ndarray  # (n_envs, capacity) int64

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        seed: int | None = None,
    ) -> None:
        _check_observation_space(observation_space)
        _check_action_space(action_space)
        if optimize_memory_usage:
            raise ValueError(
                "SequenceReplayBuffer always stores each frame once; pass optimize_memory_usage=False "
                "(SB3's memory-optimized path would also edit ReplayBuffer fields this buffer does not have)"
            )
        if n_envs < 1 or buffer_size // n_envs < 2:
            raise ValueError(f"buffer_size={buffer_size} leaves fewer than 2 frames per env for n_envs={n_envs}")
        super().__init__(buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.total_buffer_size = int(buffer_size)
        self.buffer_size = int(buffer_size) // n_envs
        self.optimize_memory_usage = False
        self.seed = seed
        if seed is None:
            seed = int(np.random.randint(0, 2**63 - 1, dtype=np.int64))
        self.rng = np.random.default_rng(seed)
        per_frame = int(np.prod(self.obs_shape)) + 4 * self.action_dim + 4 + 1 + 1 + 8
        memory = psutil.virtual_memory().total + psutil.swap_memory().total
        if self.n_envs * self.buffer_size * per_frame > memory:
            raise self._too_big(per_frame, memory)
        try:
            self._allocate()
        except MemoryError as err:
            raise self._too_big(per_frame, psutil.virtual_memory().available) from err
        if self.nbytes > psutil.virtual_memory().available:
            warnings.warn(
                f"the replay buffer can grow to {self.nbytes / 1e9:.2f} GB, more than the "
                f"{psutil.virtual_memory().available / 1e9:.2f} GB available now",
                stacklevel=2,
            )

    def _too_big(self, per_frame: int, memory: int | None) -> ValueError:
        """The error for a buffer that cannot fit in ``memory`` bytes, with the largest ``buffer_size`` that would."""
        need = self.n_envs * self.buffer_size * per_frame
        there = f", more than this machine's {memory / 2**30:.1f} GiB" if memory else ""
        half = max(2, int(memory // 2 // per_frame)) if memory else 0
        nice = half // 10 ** (len(str(half)) - 1) * 10 ** (len(str(half)) - 1)  # its first digit, then zeros
        fit = f", e.g. -p buffer_size={nice} (half of the memory)" if memory else " (-p buffer_size=...)"
        shape = "x".join(str(n) for n in self.obs_shape)
        return ValueError(f"buffer_size={self.total_buffer_size} frames of {shape} need {need / 2**30:.1f} GiB{there}; "
                          f"lower buffer_size{fit}")

    def _allocate(self) -> None:
        """Fresh zeroed arrays (their pages committed only when written: :func:`lazy_zeros`) and counters."""
        shape = (self.n_envs, self.buffer_size)
        self.observations = lazy_zeros((*shape, *self.obs_shape), np.uint8)
        self.actions = lazy_zeros((*shape, self.action_dim), np.float32)
        self.rewards = lazy_zeros(shape, np.float32)
        self.is_first = lazy_zeros(shape, bool)
        self.is_terminal = lazy_zeros(shape, bool)
        self.episode_ids = lazy_zeros(shape, np.int64)
        self._written = np.zeros(self.n_envs, dtype=np.int64)  # frames ever written, per env
        self._episodes = np.zeros(self.n_envs, dtype=np.int64)  # episodes started, per env
        self._in_episode = np.zeros(self.n_envs, dtype=bool)  # whether the env's episode is in progress
        self._sync_sb3_fields()

    def _sync_sb3_fields(self) -> None:
        """Keep ``BaseBuffer.pos``/``full`` meaningful: full once every ring wrapped, else pos = size()."""
        self.full = bool((self._written >= self.buffer_size).all())
        self.pos = 0 if self.full else self.size()

    def end_episodes(self) -> None:
        """Mark every env's episode as ended: the next ``add`` of each env starts a new one (after a resume)."""
        self._in_episode[:] = False

    def reset(self) -> None:
        """Drop all stored data, episode counters and in-progress episodes (the RNG keeps its state)."""
        super().reset()
        self._allocate()

    # ---------------------------------------------------------------- sizes

    @property
    def _counts(self) -> np.ndarray:
        """Frames stored per env, (n_envs,) int64."""
        return np.minimum(self._written, self.buffer_size)

    @property
    def num_frames(self) -> int:
        """Frames stored, over all envs."""
        return int(self._counts.sum())

    @property
    def frames_stored(self) -> np.ndarray:
        """Frames stored per env, (n_envs,) int64: each env's slots ``0 .. count - 1`` hold data."""
        return self._counts.copy()

    @property
    def episodes_started(self) -> np.ndarray:
        """Episodes begun per env, (n_envs,) int64 (the next one gets this id)."""
        return self._episodes.copy()

    def stored_episodes(self, env: int) -> list[tuple[int, np.ndarray]]:
        """``env``'s stored episodes, oldest first: (episode id, its ring slots in time order, int64). The oldest
        one of a wrapped ring may have lost its first frames (its first slot then has ``is_first`` False)."""
        count = int(min(self._written[env], self.buffer_size))
        chrono = (self._written[env] - count + np.arange(count, dtype=np.int64)) % self.buffer_size
        ids = self.episode_ids[env, chrono]
        bounds = [0, *(np.flatnonzero(np.diff(ids)) + 1).tolist(), count]
        return [(int(ids[a]), chrono[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]

    def size(self) -> int:
        """SB3 semantics: rows per env, ``num_frames // n_envs`` (equals ``buffer_size`` once all rings are full)."""
        return self.num_frames // self.n_envs

    @property
    def bytes_per_frame(self) -> int:
        """Bytes per stored step: frame (C*H*W uint8) + action (4*A) + reward (4) + 2 flags (2) + episode id (8).

        For 3x64x64 frames and a 6-dim action: 12,288 + 24 + 4 + 2 + 8 = 12,326 (+0.3% over the raw frame).
        """
        return int(np.prod(self.obs_shape)) + 4 * self.action_dim + 4 + 2 + 8

    @property
    def nbytes(self) -> int:
        """Bytes allocated by the storage arrays (virtual: pages are committed as frames are written)."""
        arrays = (self.observations, self.actions, self.rewards, self.is_first, self.is_terminal, self.episode_ids)
        return int(sum(a.nbytes for a in arrays))

    # ---------------------------------------------------------------- adding

    def _write(
        self, env: int, frame: np.ndarray, action: np.ndarray | float, reward: float, first: bool, terminal: bool
    ) -> None:
        """Write one step at ``env``'s head and advance it."""
        slot = int(self._written[env] % self.buffer_size)
        self.observations[env, slot] = frame
        self.actions[env, slot] = action
        self.rewards[env, slot] = reward
        self.is_first[env, slot] = first
        self.is_terminal[env, slot] = terminal
        self.episode_ids[env, slot] = self._episodes[env] - 1
        self._written[env] += 1

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one vectorized step (SB3 contract): arrays with a leading n_envs dim.

        ``obs`` (n_envs, C, H, W) is stored only when an env's episode starts (first add ever or first after
        its ``done``); ``next_obs`` (already the terminal observation where ``done``) is always stored with
        ``action`` (n_envs, A) and ``reward`` (n_envs,). ``is_terminal = done and not TimeLimit.truncated``.
        """
        n = self.n_envs
        obs = np.asarray(obs).reshape((n, *self.obs_shape))
        next_obs = np.asarray(next_obs).reshape((n, *self.obs_shape))
        action = np.asarray(action, dtype=np.float32).reshape((n, self.action_dim))
        reward = np.asarray(reward, dtype=np.float32).reshape(n)
        done = np.asarray(done, dtype=bool).reshape(n)
        for env in range(n):
            if not self._in_episode[env]:
                self._episodes[env] += 1
                self._write(env, obs[env], 0.0, 0.0, first=True, terminal=False)
                self._in_episode[env] = True
            terminal = bool(done[env]) and not infos[env].get("TimeLimit.truncated", False)
            self._write(env, next_obs[env], action[env], float(reward[env]), first=False, terminal=terminal)
            if done[env]:
                self._in_episode[env] = False
        self._sync_sb3_fields()

    # ---------------------------------------------------------------- windows

    def _check_seq_len(self, seq_len: int) -> None:
        if seq_len < 1 or seq_len > self.buffer_size:
            raise ValueError(f"seq_len must be in [1, {self.buffer_size}] (the per-env capacity), got {seq_len}")

    def _valid_starts(self, env: int, seq_len: int) -> np.ndarray:
        """Absolute frame indices (int64) of every valid length-``seq_len`` window start in ``env``'s ring."""
        count = int(min(self._written[env], self.buffer_size))
        if count < seq_len:
            return np.zeros(0, dtype=np.int64)
        starts = self._written[env] - count + np.arange(count - seq_len + 1, dtype=np.int64)
        ids = self.episode_ids[env]
        cap = self.buffer_size
        return starts[ids[starts % cap] == ids[(starts + seq_len - 1) % cap]]

    def num_valid_windows(self, seq_len: int) -> int:
        """Number of length-``seq_len`` windows inside one episode and not across a write head (O(frames))."""
        self._check_seq_len(seq_len)
        return int(sum(len(self._valid_starts(env, seq_len)) for env in range(self.n_envs)))

    def can_sample(self, seq_len: int) -> bool:
        """Whether at least one valid window of ``seq_len`` frames exists (O(1) once the newest one is valid)."""
        self._check_seq_len(seq_len)
        cap = self.buffer_size
        for env in range(self.n_envs):
            if min(self._written[env], cap) >= seq_len:
                last = self._written[env] - 1
                if self.episode_ids[env, last % cap] == self.episode_ids[env, (last - seq_len + 1) % cap]:
                    return True
        return self.num_valid_windows(seq_len) > 0

    def _longest_episode(self) -> int:
        longest = 0
        for env in range(self.n_envs):
            count = int(min(self._written[env], self.buffer_size))
            if count:
                chrono = (self._written[env] - count + np.arange(count)) % self.buffer_size
                longest = max(longest, int(np.unique(self.episode_ids[env, chrono], return_counts=True)[1].max()))
        return longest

    def _no_window_error(self, seq_len: int) -> ValueError:
        return ValueError(
            f"no window of {seq_len} frames to sample yet: {self.num_frames} frames stored over {self.n_envs} "
            f"env(s), the longest episode in the buffer has {self._longest_episode()} frames"
        )

    def sample_indices(self, batch_size: int, seq_len: int) -> np.ndarray:
        """Draw ``batch_size`` windows uniformly over all valid windows; flat indices into (n_envs * capacity).

        Returns (B, T) int64; ``index = env * capacity + slot``. Rejection sampling (bounded rounds) over all
        in-range starts, then an exact draw among the valid starts for any still missing.
        """
        self._check_seq_len(seq_len)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        cap, ids = self.buffer_size, self.episode_ids
        counts = self._counts
        candidates = np.maximum(counts - seq_len + 1, 0)
        oldest = self._written - counts
        cum = np.cumsum(candidates)
        total = int(cum[-1])
        if total == 0:
            raise self._no_window_error(seq_len)
        envs, starts = [], []
        need = batch_size
        for _ in range(_REJECTION_ROUNDS):
            r = self.rng.integers(0, total, size=max(2 * need, 8))
            env = np.searchsorted(cum, r, side="right")
            start = oldest[env] + r - (cum[env] - candidates[env])
            ok = ids[env, start % cap] == ids[env, (start + seq_len - 1) % cap]
            envs.append(env[ok][:need])
            starts.append(start[ok][:need])
            need -= len(envs[-1])
            if need == 0:
                break
        if need > 0:
            valid = [self._valid_starts(e, seq_len) for e in range(self.n_envs)]
            all_starts = np.concatenate(valid)
            if len(all_starts) == 0:
                raise self._no_window_error(seq_len)
            all_envs = np.repeat(np.arange(self.n_envs), [len(v) for v in valid])
            pick = self.rng.integers(0, len(all_starts), size=need)
            envs.append(all_envs[pick])
            starts.append(all_starts[pick])
        env = np.concatenate(envs).astype(np.int64)
        start = np.concatenate(starts).astype(np.int64)
        return env[:, None] * cap + (start[:, None] + np.arange(seq_len)) % cap

    def sample(self, batch_size: int, seq_len: int, env: VecNormalize | None = None) -> SequenceBatch:
        """``batch_size`` windows of ``seq_len`` frames, uniform over valid windows (see ``sample_indices``).

        ``env`` (a ``VecNormalize``) only normalizes rewards; image observations are returned raw.
        """
        return self._get_samples(self.sample_indices(batch_size, seq_len), env=env)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> SequenceBatch:
        """Gather flat (B, T) indices from ``sample_indices`` into a ``SequenceBatch``."""
        flat = self.n_envs * self.buffer_size
        reward = self._normalize_reward(self.rewards.reshape(flat)[batch_inds], env)
        arrays = (
            np.take(self.observations.reshape(flat, *self.obs_shape), batch_inds, axis=0),
            np.take(self.actions.reshape(flat, self.action_dim), batch_inds, axis=0),
            np.asarray(reward, dtype=np.float32),
            self.is_first.reshape(flat)[batch_inds],
            self.is_terminal.reshape(flat)[batch_inds],
        )
        return SequenceBatch(*(th.from_numpy(np.ascontiguousarray(a)).to(self.device) for a in arrays))

    # ---------------------------------------------------------------- save / load

    def _space_meta(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        space = self.action_space
        arrays: dict[str, np.ndarray] = {
            "obs_low": np.asarray(self.observation_space.low),
            "obs_high": np.asarray(self.observation_space.high),
        }
        if isinstance(space, spaces.Box):
            meta = {"kind": "Box", "dtype": str(space.dtype)}
            arrays["action_low"] = np.asarray(space.low)
            arrays["action_high"] = np.asarray(space.high)
        else:
            meta = {"kind": "Discrete", "n": int(space.n), "start": int(space.start)}
        return meta, arrays

    def save(self, path: str | Path, compress: bool = False) -> Path:
        """Write the buffer atomically as an ``.npz`` at exactly ``path`` (loads without pickle).

        Holds only the filled part of each ring (in slot order), write counters, episode counters, the
        in-progress-episode flags, the spaces and the RNG state. ``compress`` trades speed for size.
        """
        action_meta, arrays = self._space_meta()
        meta = {
            "format": _FORMAT,
            "version": _VERSION,
            "buffer_size": self.total_buffer_size,
            "capacity": self.buffer_size,
            "n_envs": self.n_envs,
            "obs_shape": list(self.obs_shape),
            "obs_dtype": str(self.observation_space.dtype),
            "action_space": action_meta,
            "action_dim": self.action_dim,
            "seed": self.seed,
            "rng_state": self.rng.bit_generator.state,
        }
        encoded = json.dumps(meta, default=lambda o: o.tolist()).encode()
        arrays["meta"] = np.frombuffer(encoded, dtype=np.uint8)
        arrays["written"] = self._written
        arrays["episodes"] = self._episodes
        arrays["in_episode"] = self._in_episode
        for env, count in enumerate(self._counts):
            for name in ("observations", "actions", "rewards", "is_first", "is_terminal", "episode_ids"):
                arrays[f"{name}_{env}"] = getattr(self, name)[env, :count]
        return atomic_save_npz(path, compress=compress, **arrays)

    @classmethod
    def load(cls, path: str | Path, device: th.device | str = "auto") -> SequenceReplayBuffer:
        """Rebuild a buffer written by ``save``; adding and sampling continue exactly where they stopped."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no replay buffer file at {path}")
        try:
            with zipfile.ZipFile(path) as zf:
                return cls._from_npz(zf, device)
        except (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile, zlib.error) as err:
            raise ValueError(
                f"cannot load replay buffer {path}: truncated, corrupt or not written by "
                f"SequenceReplayBuffer.save ({type(err).__name__}: {err})"
            ) from err

    @classmethod
    def _from_npz(cls, zf: zipfile.ZipFile, device: th.device | str) -> SequenceReplayBuffer:
        data = SmallArrays(zf)
        meta = json.loads(bytes(data["meta"]).decode())
        if meta.get("format") != _FORMAT or meta.get("version") != _VERSION:
            raise ValueError(f"unknown format {meta.get('format')!r} version {meta.get('version')!r}")
        obs_space = spaces.Box(low=data["obs_low"], high=data["obs_high"], dtype=np.dtype(meta["obs_dtype"]))
        act = meta["action_space"]
        if act["kind"] == "Box":
            action_space: spaces.Space = spaces.Box(
                low=data["action_low"], high=data["action_high"], dtype=np.dtype(act["dtype"])
            )
        else:
            action_space = spaces.Discrete(act["n"], start=act["start"])
        buf = cls(meta["buffer_size"], obs_space, action_space, device=device, n_envs=meta["n_envs"], seed=0)
        if buf.buffer_size != meta["capacity"] or list(buf.obs_shape) != meta["obs_shape"]:
            raise ValueError("stored capacity or observation shape does not match the rebuilt buffer")
        buf.seed = meta["seed"]
        state = meta["rng_state"]
        if state.get("bit_generator") not in _BIT_GENERATORS:
            raise ValueError(f"unknown bit generator {state.get('bit_generator')!r}")
        bit_generator = getattr(np.random, state["bit_generator"])()
        bit_generator.state = state
        buf.rng = np.random.Generator(bit_generator)
        shape = (buf.n_envs,)
        written, episodes, in_episode = data["written"], data["episodes"], data["in_episode"]
        if written.shape != shape or episodes.shape != shape or in_episode.shape != shape:
            raise ValueError("per-env counters have the wrong shape")
        if (written < 0).any() or (episodes < 0).any():
            raise ValueError("negative counters")
        buf._written[:] = written
        buf._episodes[:] = episodes
        buf._in_episode[:] = in_episode
        for env, count in enumerate(buf._counts):
            for name in ("observations", "actions", "rewards", "is_first", "is_terminal", "episode_ids"):
                read_array_into(zf, f"{name}_{env}", getattr(buf, name)[env, :count])
        buf._sync_sb3_fields()
        return buf
