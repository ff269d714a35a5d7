"""SequenceReplayBuffer (frames stored once, windows inside one episode) and the atomic writers."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from vmbrl3_sb3.agent.buffers import SequenceBatch, SequenceReplayBuffer
from vmbrl3_sb3.common.io import atomic_save_npz, atomic_write

OBS = spaces.Box(0, 255, (3, 8, 8), np.uint8)
ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)


def frame(env: int, ep: int, t: int, shape: tuple[int, ...] = (3, 8, 8)) -> np.ndarray:
    """Channel 0 = step t, channel 1 = episode number, channel 2 = env index."""
    out = np.empty(shape, np.uint8)
    out[0], out[1], out[2] = t, ep, env
    return out


class Driver:
    """Feeds a buffer like SB3's ``_store_transition``: per-env episode lengths, optional truncations.

    Step t -> t+1 of an episode takes action (t+1, -(t+1)) and gives reward 100 + t + 1, so the frame with
    step s must carry action[0] == s and reward == 100 + s (0 for reset frames).
    """

    def __init__(self, buf: SequenceReplayBuffer, lengths: list[list[int]], truncated: frozenset = frozenset()):
        self.buf, self.lengths, self.truncated = buf, lengths, truncated
        self.n = len(lengths)
        self.t = [0] * self.n
        self.ep = [0] * self.n

    def length(self, env: int) -> int:
        lens = self.lengths[env]
        return lens[self.ep[env] % len(lens)]

    def step(self, steps: int = 1) -> None:
        for _ in range(steps):
            obs = np.stack([frame(e, self.ep[e] % 256, self.t[e]) for e in range(self.n)])
            nxt = np.stack([frame(e, self.ep[e] % 256, self.t[e] + 1) for e in range(self.n)])
            action = np.array([[t + 1, -(t + 1)] for t in self.t], np.float32)
            reward = np.array([100.0 + t + 1 for t in self.t], np.float32)
            done = np.array([self.t[e] + 1 == self.length(e) for e in range(self.n)])
            infos = [{} for _ in range(self.n)]
            for e in range(self.n):
                if done[e]:
                    infos[e]["terminal_observation"] = nxt[e]
                    if (e, self.ep[e]) in self.truncated:
                        infos[e]["TimeLimit.truncated"] = True
            self.buf.add(obs, nxt, action, reward, done, infos)
            for e in range(self.n):
                if done[e]:
                    self.t[e], self.ep[e] = 0, self.ep[e] + 1
                else:
                    self.t[e] += 1


def decode(batch: SequenceBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(step, episode, env) per position, each (B, T) int."""
    obs = batch.obs.numpy().astype(np.int64)
    return obs[:, :, 0, 0, 0], obs[:, :, 1, 0, 0], obs[:, :, 2, 0, 0]


def check_windows(buf: SequenceReplayBuffer, idx: np.ndarray, batch: SequenceBatch) -> None:
    """Windows are contiguous steps of one episode of one env, with ids constant."""
    step, ep, env = decode(batch)
    assert (np.diff(step, axis=1) == 1).all()
    assert (ep == ep[:, :1]).all() and (env == env[:, :1]).all()
    ids = buf.episode_ids.reshape(-1)[idx]
    assert (ids == ids[:, :1]).all()
    assert (idx // buf.buffer_size == env[:, :1]).all()


def test_frames_stored_once():
    buf = SequenceReplayBuffer(100, OBS, ACT, device="cpu", seed=0)
    Driver(buf, [[50]]).step(7)
    assert buf.num_frames == 8 and buf.size() == 8
    np.testing.assert_array_equal(buf.observations[0, 0], frame(0, 0, 0))
    assert buf.is_first[0, 0] and not buf.is_first[0, 1:8].any()
    assert (buf.actions[0, 0] == 0).all() and buf.rewards[0, 0] == 0
    np.testing.assert_array_equal(buf.observations[0, 7], frame(0, 0, 7))


def test_alignment_of_actions_rewards_flags():
    buf = SequenceReplayBuffer(200, OBS, ACT, device="cpu", seed=1)
    lengths = [12, 9, 10]
    Driver(buf, [lengths], truncated=frozenset({(0, 2)})).step(sum(lengths))
    assert buf.num_frames == sum(lengths) + 3
    batch = buf.sample(500, 4)
    assert batch.obs.shape == (500, 4, 3, 8, 8) and batch.obs.dtype == th.uint8
    assert batch.action.shape == (500, 4, 2) and batch.action.dtype == th.float32
    assert batch.reward.shape == (500, 4) and batch.reward.dtype == th.float32
    assert batch.is_first.dtype == th.bool and batch.is_terminal.dtype == th.bool
    step, ep, _ = decode(batch)
    np.testing.assert_array_equal(batch.action[..., 0].numpy(), step)
    np.testing.assert_array_equal(batch.action[..., 1].numpy(), -step)
    np.testing.assert_array_equal(batch.reward.numpy(), np.where(step == 0, 0.0, 100.0 + step))
    np.testing.assert_array_equal(batch.is_first.numpy(), step == 0)
    ends = np.array(lengths)[ep]
    np.testing.assert_array_equal(batch.is_terminal.numpy(), (step == ends) & (ep != 2))
    assert batch.is_terminal.any() and batch.is_first.any()
    assert not batch.is_terminal[ep == 2].any()


def test_uniform_over_valid_windows():
    buf = SequenceReplayBuffer(200, OBS, ACT, device="cpu", seed=2)
    Driver(buf, [[6, 3, 11]]).step(20)  # frames 7 + 4 + 12; windows of 4: 4 + 1 + 9
    assert buf.num_valid_windows(4) == 14 and buf.can_sample(4)
    assert buf.num_valid_windows(12) == 1 and not buf.can_sample(13)
    idx = buf.sample_indices(14_000, 4)
    starts, hits = np.unique(idx[:, 0], return_counts=True)
    assert len(starts) == 14
    assert hits.min() > 800 and hits.max() < 1200


def test_no_window_crosses_episode_or_write_head():
    buf = SequenceReplayBuffer(40, OBS, ACT, device="cpu", seed=3)
    drv = Driver(buf, [[13, 7, 90]])
    drv.step(200)  # wraps the 40-frame ring several times
    assert buf.num_frames == 40 and buf.full
    for _ in range(3):
        idx = buf.sample_indices(400, 5)
        check_windows(buf, idx, buf._get_samples(idx))
        drv.step(17)
    drv.lengths = [[1000]]  # one episode longer than the ring: the ring holds a single episode id
    drv.step(120)
    assert (buf.episode_ids[0] == buf.episode_ids[0, 0]).all()
    assert buf.num_valid_windows(5) == 36
    idx = buf.sample_indices(1000, 5)
    check_windows(buf, idx, buf._get_samples(idx))
    assert buf.num_valid_windows(40) == 1
    idx = buf.sample_indices(3, 40)
    check_windows(buf, idx, buf._get_samples(idx))


def test_two_envs_with_different_episode_ends():
    buf = SequenceReplayBuffer(2 * 30, OBS, ACT, device="cpu", n_envs=2, seed=4)
    assert buf.buffer_size == 30
    drv = Driver(buf, [[5, 8], [11]])
    drv.step(25)
    assert buf._counts.tolist() == [29, 28]  # env 0 starts more episodes: one reset frame each
    idx = buf.sample_indices(2000, 3)
    batch = buf._get_samples(idx)
    check_windows(buf, idx, batch)
    assert set(np.unique(decode(batch)[2])) == {0, 1}


def test_not_enough_frames_error_and_bad_args():
    buf = SequenceReplayBuffer(100, OBS, ACT, device="cpu", seed=0)
    with pytest.raises(ValueError, match="0 frames stored"):
        buf.sample(2, 3)
    Driver(buf, [[3, 4]]).step(7)  # episodes of 4 and 5 frames
    assert not buf.can_sample(6) and buf.can_sample(5)
    with pytest.raises(ValueError, match=r"9 frames stored.*longest episode in the buffer has 5 frames"):
        buf.sample(2, 6)
    with pytest.raises(ValueError, match="seq_len"):
        buf.sample(2, 0)


def test_seed_fixes_samples():
    def filled(seed: int) -> SequenceReplayBuffer:
        buf = SequenceReplayBuffer(300, OBS, ACT, device="cpu", n_envs=2, seed=seed)
        Driver(buf, [[9, 14], [20]]).step(100)
        return buf

    a, b, c = filled(7), filled(7), filled(8)
    for _ in range(3):
        sa, sb = a.sample(16, 6), b.sample(16, 6)
        assert all(th.equal(x, y) for x, y in zip(sa, sb, strict=True))
    assert not th.equal(a.sample(16, 6).obs, c.sample(16, 6).obs)


def test_seed_none_follows_numpy_global_seed():
    np.random.seed(123)
    a = SequenceReplayBuffer(50, OBS, ACT, device="cpu")
    np.random.seed(123)
    b = SequenceReplayBuffer(50, OBS, ACT, device="cpu")
    assert a.rng.integers(1 << 30) == b.rng.integers(1 << 30)


def assert_same_state(a: SequenceReplayBuffer, b: SequenceReplayBuffer) -> None:
    for name in ("observations", "actions", "rewards", "is_first", "is_terminal", "episode_ids",
                 "_written", "_episodes", "_in_episode"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.pos, a.full, a.num_frames) == (b.pos, b.full, b.num_frames)


def test_save_load_roundtrip_and_continue(tmp_path):
    def filled() -> tuple[SequenceReplayBuffer, Driver]:
        buf = SequenceReplayBuffer(2 * 50, OBS, ACT, device="cpu", n_envs=2, seed=11)
        drv = Driver(buf, [[9, 14], [33]], truncated=frozenset({(1, 0)}))
        drv.step(70)  # ring 0 wrapped, both envs mid-episode
        return buf, drv

    buf, drv = filled()
    twin, twin_drv = filled()
    assert buf._in_episode.all() and buf._written[0] > 50
    path = buf.save(tmp_path / "sub" / "replay.npz")
    assert path.exists() and not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]
    with np.load(path, allow_pickle=False) as data:  # loads without pickle
        assert "observations_0" in data and data["observations_1"].shape[0] == buf._counts[1]
    loaded = SequenceReplayBuffer.load(path, device="cpu")
    assert_same_state(loaded, twin)
    assert loaded.action_space == ACT and loaded.observation_space == OBS
    for _ in range(3):
        assert all(th.equal(x, y) for x, y in zip(loaded.sample(8, 5), twin.sample(8, 5), strict=True))
    drv.buf = loaded
    drv.step(45)
    twin_drv.step(45)
    assert_same_state(loaded, twin)
    assert all(th.equal(x, y) for x, y in zip(loaded.sample(8, 5), twin.sample(8, 5), strict=True))


def test_save_load_empty_and_discrete(tmp_path):
    buf = SequenceReplayBuffer(20, OBS, spaces.Discrete(4), device="cpu", seed=0)
    loaded = SequenceReplayBuffer.load(buf.save(tmp_path / "empty.npz", compress=True))
    assert loaded.num_frames == 0 and loaded.action_space == spaces.Discrete(4)


def test_truncated_or_corrupt_file_errors(tmp_path):
    buf = SequenceReplayBuffer(100, OBS, ACT, device="cpu", seed=0)
    Driver(buf, [[10]]).step(30)
    path = buf.save(tmp_path / "replay.npz")
    raw = path.read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated.npz"):
        SequenceReplayBuffer.load(bad)
    flipped = bytearray(raw)
    flipped[len(raw) // 3] ^= 0xFF  # inside the frame data: caught by the zip CRC check
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="truncated.npz"):
        SequenceReplayBuffer.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz"):
        SequenceReplayBuffer.load(other)
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        SequenceReplayBuffer.load(tmp_path / "missing.npz")


def test_reset_clears_everything():
    buf = SequenceReplayBuffer(30, OBS, ACT, device="cpu", seed=0)
    Driver(buf, [[8]]).step(40)
    buf.reset()
    assert buf.num_frames == 0 and buf.size() == 0 and not buf.full and buf.pos == 0
    assert not buf._in_episode.any() and buf._episodes.sum() == 0 and not buf.can_sample(1)
    Driver(buf, [[8]]).step(3)
    assert buf.num_frames == 4 and buf.is_first[0, 0]


@pytest.mark.slow  # a subprocess
def test_bytes_per_frame_and_lazy_allocation():
    obs = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    buf = SequenceReplayBuffer(1000, obs, spaces.Box(-1, 1, (6,), np.float32), device="cpu")
    assert buf.bytes_per_frame == 12_288 + 24 + 4 + 2 + 8
    assert abs(buf.bytes_per_frame / 12_288 - 1) < 0.05
    assert buf.nbytes == 1000 * buf.bytes_per_frame
    if not os.path.exists("/proc/self/statm"):
        pytest.skip("resident memory is read from /proc/self/statm")
    # In a fresh process, with malloc as the agent sets it (vmbrl3_sb3.agent.allocator: no mmap, no trimming),
    # where np.zeros would zero and commit the whole buffer at once and keep its pages after it is freed.
    code = (
        "import numpy as np, os\n"
        "from gymnasium import spaces\n"
        "from vmbrl3_sb3.agent.allocator import keep_freed_memory\n"
        "from vmbrl3_sb3.agent.buffers import SequenceReplayBuffer\n"
        "def rss():\n"
        "    return int(open('/proc/self/statm').read().split()[1]) * os.sysconf('SC_PAGE_SIZE')\n"
        "keep_freed_memory()\n"
        "before = rss()\n"
        "big = SequenceReplayBuffer(300_000, spaces.Box(0, 255, (3, 64, 64), np.uint8),\n"
        "                           spaces.Box(-1, 1, (6,), np.float32), device='cpu')\n"
        "made = rss() - before\n"
        "big.observations[0, :50_000] = 1\n"
        "written = rss() - before\n"
        "nbytes = big.nbytes\n"
        "del big\n"
        "print(nbytes, made, written, rss() - before)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    nbytes, made, written, freed = map(int, done.stdout.split()[-4:])
    assert nbytes > 3.6e9
    assert made < 100e6  # pages are committed when written
    assert written > 0.6e9  # 50,000 frames of 12,288 bytes
    assert freed < 100e6  # and handed back when the buffer goes


@pytest.mark.parametrize(
    "space",
    [
        spaces.Box(0, 255, (64, 64, 3), np.uint8),  # channel-last
        spaces.Box(0.0, 1.0, (3, 64, 64), np.float32),  # float
        spaces.Box(0, 255, (64, 64), np.uint8),
        spaces.Discrete(5),
    ],
)
def test_rejects_non_channel_first_uint8_images(space):
    with pytest.raises(ValueError, match="channel-first uint8"):
        SequenceReplayBuffer(100, space, ACT)


def test_constructor_args():
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        SequenceReplayBuffer(100, OBS, ACT, optimize_memory_usage=True)
    with pytest.raises(ValueError, match="fewer than 2 frames"):
        SequenceReplayBuffer(3, OBS, ACT, n_envs=2)


class CountingImageEnv(gym.Env):
    """64x64x3 frames whose pixels encode the step; terminates every 7th step, time limit at 5 otherwise."""

    observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, terminate: bool):
        self.terminate, self.t = terminate, 0

    def _obs(self) -> np.ndarray:
        return np.full((64, 64, 3), self.t, np.uint8)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        return self._obs(), float(self.t), self.terminate and self.t == 7, False, {}


def test_plugs_into_sb3_off_policy_algorithm():
    from gymnasium.wrappers import TimeLimit
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: TimeLimit(CountingImageEnv(True), 10), lambda: TimeLimit(CountingImageEnv(False), 5)])
    policy_kwargs = {"features_extractor_kwargs": {"features_dim": 8}}
    model = SAC("CnnPolicy", env, buffer_size=400, learning_starts=10**6, seed=0, device="cpu",
                replay_buffer_class=SequenceReplayBuffer, policy_kwargs=policy_kwargs)
    model.learn(total_timesteps=60)
    buf = model.replay_buffer
    assert isinstance(buf, SequenceReplayBuffer) and buf.obs_shape == (3, 64, 64)
    for e, (length, terminal) in enumerate([(7, True), (5, False)]):
        n = int(buf._counts[e])
        steps = buf.observations[e, :n, 0, 0, 0].astype(int)
        episodes = int(np.ceil(30 / length))
        assert n == 30 + episodes
        expected = np.concatenate([np.arange(length + 1)] * episodes)[:n]
        np.testing.assert_array_equal(steps, expected)
        np.testing.assert_array_equal(buf.is_first[e, :n], expected == 0)
        np.testing.assert_array_equal(buf.is_terminal[e, :n], (expected == length) & terminal)
        np.testing.assert_array_equal(buf.rewards[e, :n], expected.astype(np.float32))
    batch = buf.sample(4, 5)
    assert batch.obs.shape == (4, 5, 3, 64, 64)


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    path = tmp_path / "f.bin"
    atomic_write(path, lambda f: f.write(b"old"))

    def failing(f):
        f.write(b"partial")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        atomic_write(path, failing)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["f.bin"]
    atomic_save_npz(path, a=np.arange(3))
    with np.load(path, allow_pickle=False) as data:
        np.testing.assert_array_equal(data["a"], np.arange(3))
    with pytest.raises(TypeError, match="object"):
        atomic_save_npz(tmp_path / "o.npz", a=np.array([{}], dtype=object))


def test_sample_timing_report():
    """Not an assertion on speed: prints the time of sample(16, 50) from a 100k-frame buffer."""
    if os.environ.get("VMBRL3_BUFFER_TIMING") != "1":
        pytest.skip("set VMBRL3_BUFFER_TIMING=1 to time sampling from a 100k-frame buffer")
    obs = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    buf = SequenceReplayBuffer(100_000, obs, spaces.Box(-1, 1, (6,), np.float32), device="cpu", seed=0)
    pool = np.random.default_rng(0).integers(0, 256, (64, 1, 3, 64, 64), dtype=np.uint8)
    action, reward = np.zeros((1, 6), np.float32), np.zeros(1, np.float32)
    for i in range(100_000 - 200):  # episodes of 500 steps (501 frames), as DMC at action repeat 2
        done = np.array([i % 500 == 499])
        buf.add(pool[i % 64], pool[(i + 1) % 64], action, reward, done, [{}])
    assert buf.num_frames == 100_000
    buf.sample(16, 50)
    times = []
    for _ in range(50):
        t0 = time.perf_counter()
        buf.sample(16, 50)
        times.append(time.perf_counter() - t0)
    print(f"\nsample(16, 50) from 100k frames: median {1e3 * np.median(times):.2f} ms, min {1e3 * min(times):.2f} ms")
