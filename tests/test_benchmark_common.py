import json
import sys

import matplotlib.image
import numpy as np
import pytest

from benchmarks.common import subplots, write_json
from vmbrl3_sb3.app.plotting import save_figure


def test_a_benchmark_figure_needs_no_pyplot_and_is_written_whole_at_its_dpi(tmp_path):
    fig, axes = subplots(1, 2, figsize=(4.0, 2.0), dpi=50, squeeze=False)
    assert axes.shape == (1, 2)
    axes[0, 0].plot([0, 1], [1, 0])
    out = tmp_path / "missing" / "fig.png"
    assert save_figure(fig, out) == out
    assert matplotlib.image.imread(out).shape == (100, 200, 4)
    save_figure(fig, out)  # replaces the image, leaves no temporary file beside it
    assert [p.name for p in out.parent.iterdir()] == ["fig.png"]
    assert "matplotlib.pyplot" not in sys.modules or not sys.modules["matplotlib.pyplot"].get_fignums()


def test_write_json_converts_numpy_and_refuses_what_json_cannot_hold(tmp_path):
    out = tmp_path / "r.json"
    write_json(out, {"a": np.arange(3), "b": np.float32(0.5), "p": tmp_path})
    assert json.loads(out.read_text()) == {"a": [0, 1, 2], "b": 0.5, "p": str(tmp_path)}
    with pytest.raises(TypeError, match="not JSON serializable: object"):
        write_json(out, {"bad": object()})
    assert json.loads(out.read_text())["a"] == [0, 1, 2]  # the old file is left as it was
