"""Videos of the pixel envs: gymnasium's RecordVideo, SB3's VecVideoRecorder and vmbrl3's own H.264 writer."""

import gymnasium as gym
import imageio_ffmpeg
import numpy as np
import pytest
from gymnasium.wrappers import RecordVideo
from stable_baselines3.common.vec_env import DummyVecEnv, VecVideoRecorder

import wrappers  # noqa: F401  (registers the ids)
from vmbrl3_sb3.app.video import VideoRecorder, video_codec


def frames_in(path) -> int:
    return imageio_ffmpeg.count_frames_and_secs(str(path))[0]


def test_gymnasium_record_video_writes_every_frame_of_an_episode(tmp_path):
    env = gym.make("DMC-cartpole-balance", render_mode="rgb_array", render_size=64, time_limit=20)
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    [video] = (tmp_path / "videos").glob("*.mp4")
    # the reset frame and 10 steps; MoviePy 2.2 sometimes drops the last frame (duration n / fps in floats)
    assert frames_in(video) in (10, 11) and video_codec(video) == "h264"


def test_sb3_vec_video_recorder(tmp_path):
    make = lambda: gym.make("DMC-cartpole-balance", render_mode="rgb_array", render_size=64)  # noqa: E731
    venv = VecVideoRecorder(DummyVecEnv([make]), str(tmp_path), record_video_trigger=lambda step: step == 0,
                            video_length=5)
    venv.reset()
    for _ in range(6):
        venv.step(np.zeros((1, 1)))
    venv.close()
    [video] = tmp_path.glob("*.mp4")
    assert frames_in(video) in (5, 6) and video_codec(video) == "h264"  # reset + 5 steps (MoviePy may drop one)


def test_video_recorder_writes_h264_atomically(tmp_path):
    path = tmp_path / "out" / "v.mp4"
    with VideoRecorder(path, fps=10) as recorder:
        for i in range(7):
            recorder.add(np.full((64, 96, 3), 30 * i, np.uint8))
        assert not path.exists()  # only the temp file until the video is complete
    assert video_codec(path) == "h264" and frames_in(path) == 7
    reader = imageio_ffmpeg.read_frames(str(path))
    assert next(reader)["size"] == (96, 64)
    reader.close()
    with pytest.raises(ValueError, match="video frame of 32x32, but the video is 96x64"):
        with VideoRecorder(path, fps=10) as recorder:
            recorder.add(np.zeros((64, 96, 3), np.uint8))
            recorder.add(np.zeros((32, 32, 3), np.uint8))
    assert frames_in(path) == 7 and sorted(p.name for p in path.parent.iterdir()) == ["v.mp4"]  # old one kept
