"""Headless backend selection, the render settings, and the triton / GL-context order."""

import os
import subprocess
import sys

import numpy as np
import pytest

import wrappers
from wrappers.rendering import DEBIAN_PACKAGES, HeadlessGLError, probe_egl, probe_osmesa, select_gl_backend


def run_python(code, unset=(), **env_changes):
    """Run ``code`` in a fresh interpreter with ``MUJOCO_GL``, ``PYOPENGL_PLATFORM`` and ``unset`` unset."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", *unset)}
    env.update(OMP_NUM_THREADS="1", **env_changes)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def never(name):
    def probe():
        raise AssertionError(f"{name} was probed")

    return probe


@pytest.mark.slow  # a subprocess
def test_unset_mujoco_gl_picks_a_working_backend_and_renders():
    result = run_python(
        "import os, wrappers\n"
        "env = wrappers.make('DMC-cartpole-swingup')\n"
        "obs, _ = env.reset(seed=0)\n"
        "assert obs.std() > 10, obs.std()\n"
        "print(os.environ['MUJOCO_GL'], os.environ['PYOPENGL_PLATFORM'])\n"
    )
    assert result.returncode == 0, result.stderr
    backend, platform = result.stdout.split()
    assert backend in ("egl", "osmesa") and platform == backend
    assert "Exception ignored" not in result.stderr and "EGLError" not in result.stderr  # clean exit, no close()


@pytest.mark.slow  # a subprocess
def test_mujoco_imported_first_still_renders_headless():
    result = run_python(
        "import dm_control.suite, mujoco, wrappers\n"
        "env = wrappers.make('DMC-cartpole-swingup')\n"
        "assert env.reset(seed=0)[0].std() > 10\n"
    )
    assert result.returncode == 0, result.stderr


@pytest.mark.slow  # a subprocess
def test_render_then_torch_adam_step_does_not_crash():
    # With PyPI's CUDA torch, triton imported after a Mesa context exists segfaults (exit 139).
    result = run_python(
        "import wrappers, torch\n"
        "env = wrappers.make('DMC-cartpole-swingup')\n"
        "obs, _ = env.reset(seed=0)\n"
        "net = torch.nn.Conv2d(3, 4, 4, 2)\n"
        "optimizer = torch.optim.Adam(net.parameters())\n"
        "net(torch.as_tensor(obs).permute(2, 0, 1)[None].float()).mean().backward()\n"
        "optimizer.step()\n"
        "env.step(env.action_space.sample())\n"
        "print('ok')\n"
    )
    assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr


def test_a_real_probe_works_here():
    assert probe_egl() or probe_osmesa()


def test_no_working_backend_names_the_packages():
    with pytest.raises(HeadlessGLError) as error:
        select_gl_backend(environ={}, probes={"egl": lambda: False, "osmesa": lambda: False})
    message = str(error.value)
    assert DEBIAN_PACKAGES["egl"] in message and DEBIAN_PACKAGES["osmesa"] in message
    assert "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1" in message and "libosmesa6" in message


@pytest.mark.slow  # a subprocess
def test_without_any_backend_import_works_and_making_an_env_says_what_to_install():
    # glvnd with no vendor file loads no EGL driver; libosmesa6 is not installed on this image (else skip).
    if probe_osmesa():
        pytest.skip("OSMesa is installed here")
    result = run_python(
        "import wrappers\nassert wrappers.GL_BACKEND is None\nwrappers.make('DMC-cartpole-balance')\n",
        unset=("DISPLAY", "WAYLAND_DISPLAY"),
        __EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent.json",
    )
    assert result.returncode == 1 and "HeadlessGLError" in result.stderr, result.stderr
    assert "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1" in result.stderr
    assert "apt-get install libosmesa6" in result.stderr


def test_falls_back_in_order_and_sets_both_variables():
    calls = []

    def probe(name, works):
        return lambda: calls.append(name) or works

    environ = {}
    assert select_gl_backend(environ, {"egl": probe("egl", False), "osmesa": probe("osmesa", True)}) == "osmesa"
    assert environ == {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"} and calls == ["egl", "osmesa"]
    calls.clear()
    environ = {"PYOPENGL_PLATFORM": "osmesa"}  # a platform already chosen is tried first
    assert select_gl_backend(environ, {"egl": probe("egl", True), "osmesa": probe("osmesa", True)}) == "osmesa"
    assert calls == ["osmesa"]
    environ = {"DISPLAY": ":0"}
    assert select_gl_backend(environ, {"egl": lambda: False, "osmesa": lambda: False}) == "glfw"


def test_an_already_set_mujoco_gl_is_kept_without_probing():
    environ = {"MUJOCO_GL": "osmesa"}
    assert select_gl_backend(environ, {"egl": never("egl"), "osmesa": never("osmesa")}) == "osmesa"
    assert environ["PYOPENGL_PLATFORM"] == "osmesa"
    environ = {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    assert select_gl_backend(environ, {"egl": never("egl")}) == "egl"


def test_fast_render_turns_off_shadows_reflections_and_antialiasing_only_for_the_agent():
    fast = wrappers.DMCPixelEnv("cheetah", "run", render_mode="rgb_array", render_size=64)
    slow = wrappers.DMCPixelEnv("cheetah", "run", fast_render=False)
    fast_obs, _ = fast.reset(seed=0)
    slow_obs, _ = slow.reset(seed=0)
    assert np.abs(fast_obs.astype(int) - slow_obs).mean() > 1  # no shadow, no reflection, jagged edges
    np.testing.assert_array_equal(fast.render(), slow_obs)  # the people's view keeps full quality
    assert fast.model.vis.quality.offsamples == 4 and fast.model.light_castshadow.all()  # model untouched
    fast.close()
    slow.close()
