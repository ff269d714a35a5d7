"""The open-loop errors (vmbrl3_sb3.pretraining.open_loop) that pretrain validates and benchmarks/open_loop.py
reports: the point predictions compared with copying the last frame."""

import pytest
import torch

from vmbrl3_sb3.agent.world_model import TaskAgnosticModel
from vmbrl3_sb3.common.presets import get_preset
from vmbrl3_sb3.pretraining.open_loop import CONTEXT, HORIZON, open_loop_errors, open_loop_step_errors


def test_predictive_mean_beats_the_average_sample_and_a_still_video_is_copied_exactly():
    torch.manual_seed(0)
    model = TaskAgnosticModel(16, 32, get_preset("tiny")).eval()
    still = torch.randn(3, 1, 16, 32).expand(3, CONTEXT + HORIZON + 10, 16, 32)  # longer windows are cut
    result = open_loop_errors(model, still.contiguous(), samples=4)
    assert set(result) == {"sample", "mode", "mean", "copy_last", "posterior"}
    assert result["copy_last"] == 0.0
    assert result["mean"] <= result["sample"]  # the mean's error is at most the samples' average (Jensen)
    assert result["mode"] > 0 and result["posterior"] > 0  # an untrained model reconstructs nothing


def test_the_horizon_is_what_follows_the_context():
    """Predictions of a model that copies perfectly vs a moving video: only the HORIZON frames after CONTEXT count."""
    torch.manual_seed(0)
    model = TaskAgnosticModel(16, 32, get_preset("tiny")).eval()
    ramp = torch.arange(CONTEXT + HORIZON + 10, dtype=torch.float32)[None, :, None, None].expand(2, -1, 16, 32)
    copy = open_loop_errors(model, ramp.contiguous(), samples=2)["copy_last"]
    expected = torch.arange(1, HORIZON + 1, dtype=torch.float32).pow(2).mean().item()  # frame t - frame 4
    assert copy == expected
    short = open_loop_errors(model, ramp[:, :8].contiguous(), samples=2)["copy_last"]  # 5 context, 3 predicted
    assert short == torch.tensor([1.0, 4.0, 9.0]).mean().item()
    steps = open_loop_step_errors(model, ramp.contiguous(), samples=2)  # the same errors at each predicted step
    assert all(value.shape == (2, HORIZON) for value in steps.values())
    assert torch.equal(steps["copy_last"][0], torch.arange(1, HORIZON + 1, dtype=torch.float32).pow(2))


def test_the_benchmark_says_beats_copy_last_only_when_the_paired_interval_is_below_zero():
    import numpy as np

    from benchmarks.open_loop import against_copy_last
    from vmbrl3_sb3.pretraining.open_loop import open_loop_window_errors

    model = TaskAgnosticModel(16, 32, get_preset("tiny")).eval()
    video = torch.randn(6, CONTEXT + HORIZON, 16, 32)
    torch.manual_seed(0)
    errors = open_loop_window_errors(model, video, samples=2)
    assert all(value.shape == (6,) for value in errors.values())
    torch.manual_seed(0)  # the same draws: the scalars are the windows' means
    assert open_loop_errors(model, video, samples=2) == pytest.approx({k: v.mean().item() for k, v in errors.items()})
    copy = torch.tensor([0.50, 0.40, 0.60, 0.50])
    better = against_copy_last({"mean": copy - 0.1, "copy_last": copy})
    assert better["beats_copy_last"] and better["mean_minus_copy_last"] == pytest.approx(-0.1)
    noisy = against_copy_last({"mean": copy + torch.tensor([-0.2, 0.2, -0.2, 0.15]), "copy_last": copy})
    low, high = noisy["mean_minus_copy_last_ci95"]
    assert low < 0 < high and not noisy["beats_copy_last"]  # below on average, but not reliably
    # the same windows, two videos of two windows each: below copying over windows, not over 2 videos' means
    copy = torch.full((8,), 0.5)
    two = {"mean": copy - torch.tensor([0.1, 0.11, 0.09, 0.1, 0.01, 0.012, 0.008, 0.01]), "copy_last": copy}
    over_windows = against_copy_last(two)
    assert over_windows["beats_copy_last"] and "videos_scored" not in over_windows
    videos = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    over_videos = against_copy_last(two, videos)
    assert over_videos["videos_scored"] == 2 and over_videos["videos_below_copy_last"] == 2
    assert over_videos["mean_minus_copy_last_ci95_over_videos"] == pytest.approx([-0.1, -0.01])
    assert over_videos["beats_copy_last"]  # both videos below: every resample is
    named = against_copy_last(two, videos, {0: "a.npz", 1: "b.npz"})["per_video_mean_minus_copy_last"]
    assert named == pytest.approx({"a.npz": -0.1, "b.npz": -0.01})
    mixed = {"mean": copy + torch.tensor([-0.1, -0.1, -0.1, -0.1, 0.05, 0.05, 0.05, 0.05]), "copy_last": copy}
    one_above = against_copy_last(mixed, videos)
    assert one_above["videos_below_copy_last"] == 1 and not one_above["beats_copy_last"]
    assert one_above["mean_minus_copy_last_ci95_over_videos"] == pytest.approx([-0.1, 0.05])


def test_the_benchmark_groups_windows_by_source_and_by_the_policy_of_each_episode(tmp_path):
    """Copying the last frame is nearly optimal for random actions, not for an expert: ``--by policy`` tells them
    apart, from the manifest of each collection folder (``mixed`` cycles by episode)."""
    import json

    import numpy as np

    from benchmarks.open_loop import video_group
    from vmbrl3_sb3.pretraining.data import VideoFolder

    def collection(name: str, manifest: dict | None, episodes: list[int]) -> None:
        folder = tmp_path / "data" / name
        folder.mkdir(parents=True)
        for k in episodes:
            np.savez(folder / f"{name}_{k}.npz", frames=np.zeros((4, 64, 64, 3), np.uint8))
        if manifest is not None:
            entries = [{"file": f"{name}_{k}.npz", "episode": k} for k in episodes]
            (folder / "manifest.json").write_text(json.dumps({**manifest, "episodes": entries}))

    collection("dmc", {"source": "dmc", "policy": "mixed"}, [0, 1, 2, 3])
    collection("mw", {"source": "metaworld", "policy": "mixed"}, [0, 1, 2])
    collection("experts", {"source": "metaworld", "policy": "expert"}, [4])
    collection("loose", None, [0])
    collection("nosource", {"policy": "mixed"}, [1])  # which policies "mixed" cycles depends on the source
    folder = VideoFolder(tmp_path / "data")
    by_source = {v.path.name: video_group(folder, i) for i, v in enumerate(folder.videos)}
    by_policy = {v.path.name: video_group(folder, i, "policy") for i, v in enumerate(folder.videos)}
    assert by_source == {"dmc_0.npz": "dmc", "dmc_1.npz": "dmc", "dmc_2.npz": "dmc", "dmc_3.npz": "dmc",
                         "mw_0.npz": "mw", "mw_1.npz": "mw", "mw_2.npz": "mw", "experts_4.npz": "experts",
                         "loose_0.npz": "loose", "nosource_1.npz": "nosource"}
    assert by_policy == {"dmc_0.npz": "dmc/random", "dmc_1.npz": "dmc/smooth", "dmc_2.npz": "dmc/sine",
                         "dmc_3.npz": "dmc/random", "mw_0.npz": "mw/expert", "mw_1.npz": "mw/smooth",
                         "mw_2.npz": "mw/random", "experts_4.npz": "experts/expert", "loose_0.npz": "loose/unknown",
                         "nosource_1.npz": "nosource/unknown"}
    one = VideoFolder(tmp_path / "data" / "dmc")  # the videos lie in --data itself: one source, the folder's
    assert {video_group(one, i) for i in range(len(one.videos))} == {"dmc"}
    assert video_group(one, 2, "policy") == "dmc/sine"


def test_the_benchmark_plots_each_groups_per_step_curves_and_replots_a_report(tmp_path):
    """The PNG has a panel per group with ``per_step`` (three groups: three panels in a row); ``--replot`` draws it
    from the JSON alone; a report without curves (written before they were recorded) is refused by name."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    import matplotlib.image

    from benchmarks.open_loop import plot

    def group(shift: float) -> dict:
        steps = [0.001 * k for k in range(1, HORIZON + 1)]
        return {"windows": 4, "mean_minus_copy_last": shift, "mean_minus_copy_last_ci95": [shift - 1, shift + 1],
                "beats_copy_last": False, "per_step": {"mean": [x + shift for x in steps], "copy_last": steps}}

    report = {"checkpoint": "ckpt.safetensors", "results": {"a": group(0.1), "b": group(-0.1), "all": group(0.0)}}
    plot(report, tmp_path / "one.png")
    wide = matplotlib.image.imread(tmp_path / "one.png")
    report["results"]["b"].pop("per_step")
    plot(report, tmp_path / "two.png")
    narrow = matplotlib.image.imread(tmp_path / "two.png")
    assert wide.shape[1] > 1.4 * narrow.shape[1] and wide.shape[0] == narrow.shape[0]  # 3 panels vs 2
    (tmp_path / "report.json").write_text(json.dumps(report))
    subprocess.run([sys.executable, "-m", "benchmarks.open_loop", "--replot", str(tmp_path / "report.json")],
                   check=True, cwd=Path(__file__).parents[1])
    assert (tmp_path / "report.png").is_file()
    with pytest.raises(ValueError, match="no per_step"):
        plot({"results": {"all": {"windows": 1}}}, tmp_path / "none.png")
    missing = subprocess.run([sys.executable, "-m", "benchmarks.open_loop", "--data", "x"], capture_output=True,
                             text=True, cwd=Path(__file__).parents[1])
    assert missing.returncode == 2 and "--checkpoint, --out" in missing.stderr
