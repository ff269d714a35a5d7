"""``vmbrl3 plot``: the band says what it is, the format follows --out's suffix, a --log-dir folder stands for the
runs inside it, and the aggregates are rliable's (IQM with a stratified bootstrap CI, performance profiles)."""

import matplotlib.image
import numpy as np
import pytest
import yaml

from vmbrl3_sb3.app.aggregate import BAND_LABEL, bootstrap_band, iqm_with_ci
from vmbrl3_sb3.app.cli import main
from vmbrl3_sb3.app.plotting import figure, find_runs, load_curve
from vmbrl3_sb3.app.run_folder import RUN_FORMAT
from vmbrl3_sb3.common.io import atomic_save_npz


def _run(folder, env, variant, seed, scores, successes=False):
    """A run folder as vmbrl3 train leaves it: config.yml and evaluations.npz (3 episodes per evaluation)."""
    folder.mkdir(parents=True)
    config = {"format": RUN_FORMAT, "env": env, "variant": variant, "seed": seed, "action_repeat": 2, "settings": {},
              "resumed": []}
    (folder / "config.yml").write_text(yaml.safe_dump(config))
    results = np.repeat(np.asarray(scores, dtype=np.float64)[:, None], 3, axis=1)
    arrays = {"timesteps": 1000 * np.arange(1, len(scores) + 1), "results": results,
              "ep_lengths": np.full_like(results, 500)}
    if successes:
        arrays["successes"] = (results > 0.5).astype(np.float64)
    atomic_save_npz(folder / "evaluations.npz", **arrays)
    return folder


@pytest.fixture
def log_dir(tmp_path):
    """runs/ as --log-dir fills it: 2 tasks x 2 variants x 3 seeds, and one run without evaluations yet."""
    root = tmp_path / "runs"
    rng = np.random.default_rng(0)
    for env in ("DMC-cheetah-run", "DMC-walker-walk"):
        for variant, slope in (("vmbrl3", 2.0), ("scratch", 1.0)):
            for seed in range(3):
                scores = slope * np.arange(1, 6) + rng.normal(0, 0.5, 5)
                _run(root / f"{env}_{variant}_s{seed}", env, variant, seed, scores)
    (root / "fresh_run").mkdir()
    fresh = {"format": RUN_FORMAT, "env": "DMC-cheetah-run", "settings": {}, "resumed": []}  # no evaluations yet
    (root / "fresh_run" / "config.yml").write_text(yaml.safe_dump(fresh))
    return root


def test_a_log_dir_stands_for_its_runs_and_pdf_is_a_pdf(log_dir, tmp_path, capsys):
    out = tmp_path / "curves.pdf"
    assert main(["plot", str(log_dir), "--out", str(out), "--table", "--profile"]) == 0
    assert out.read_bytes().startswith(b"%PDF-")
    assert (tmp_path / "curves_profile.pdf").read_bytes().startswith(b"%PDF-")
    captured = capsys.readouterr()
    assert "curves of 12 run(s)" in captured.out and "without evaluations.npz yet" in captured.err
    table = (tmp_path / "curves.md").read_text()
    assert "| **all tasks: interquartile mean [95% CI]** | vmbrl3 | | 6 runs (2 tasks) |" in table
    png = tmp_path / "curves.png"
    assert main(["plot", str(log_dir), "--out", str(png)]) == 0
    assert png.read_bytes().startswith(b"\x89PNG") and matplotlib.image.imread(png).shape == (400, 1200, 4)
    svg = tmp_path / "curves.svg"
    assert main(["plot", str(log_dir / "DMC-cheetah-run_vmbrl3_s0"), "--out", str(svg)]) == 0
    assert b"<svg" in svg.read_bytes()[:1000]


def test_bad_plot_input_is_one_line(log_dir, tmp_path, capsys):
    assert main(["plot", str(log_dir), "--out", str(tmp_path / "curves.docx")]) == 2
    err = capsys.readouterr().err
    assert "docx is not an image format matplotlib writes; end it in one of" in err and ".pdf" in err
    assert not (tmp_path / "curves.docx").exists()
    (tmp_path / "empty").mkdir()
    assert main(["plot", str(tmp_path / "empty"), "--out", str(tmp_path / "x.png")]) == 2
    assert "is not a vmbrl3 train run folder (no config.yml in it) and holds none" in capsys.readouterr().err


def test_the_band_is_labelled_and_is_rliables_bootstrap(log_dir):
    runs = find_runs([log_dir])
    assert len(runs) == 12 and runs == sorted(runs)
    fig = figure([load_curve(r) for r in runs])
    for ax in fig.axes:
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert BAND_LABEL in labels and "vmbrl3 (mean of 3 seeds)" in labels
    values = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    low, high = bootstrap_band(values)
    np.testing.assert_array_equal(low, [0.0, 1.0])  # the mean of 3 resampled seeds reaches their min and max
    np.testing.assert_array_equal(high, [4.0, 5.0])


def test_iqm_ci_resamples_runs_within_each_task():
    scores = np.array([[0.0, 10.0], [1.0, 11.0], [2.0, 12.0], [3.0, 13.0]])  # (runs, tasks)
    iqm, low, high = iqm_with_ci(scores)
    assert iqm == pytest.approx(np.mean([2.0, 3.0, 10.0, 11.0]))  # middle half of all 8 scores
    assert low < iqm < high
    constant = iqm_with_ci(np.full((3, 2), 4.0))
    assert constant == (4.0, 4.0, 4.0)
