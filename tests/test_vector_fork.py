"""``gym.make_vec(..., vectorization_mode="async")`` with the ``fork`` start method: works, or fails fast.

Each case runs in its own process group under a timeout, so a hang fails the test (and its workers are
killed) instead of blocking the run.
"""

import os
import signal
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # env worker processes


def run_python(code: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter; a hang past ``timeout`` kills its process group and fails."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"hung for {timeout} s (workers killed)")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


ASYNC = """
import gymnasium as gym, numpy as np, wrappers
for env_id in {ids!r}:
    venv = gym.make_vec(env_id, 2, vectorization_mode="async", vector_kwargs={{"context": {context!r}}})
    obs, _ = venv.reset(seed=0)
    obs, reward, *_ = venv.step(venv.action_space.sample())
    assert obs.shape == (2, 64, 64, 3) and obs.std() > 5, (env_id, obs.shape, obs.std())
    venv.close()
print("done")
"""


def test_make_vec_async_with_fork_works():
    result = run_python(ASYNC.format(ids=["DMC-cartpole-balance", "MW-reach"], context="fork"))
    assert result.returncode == 0 and "done" in result.stdout, result.stderr


def test_fork_after_the_parent_rendered_fails_fast_and_forkserver_works():
    render_first = "import gymnasium as gym, wrappers\nenv = gym.make('DMC-cartpole-balance')\nenv.reset(seed=0)\n"
    result = run_python(render_first + ASYNC.format(ids=["DMC-cartpole-balance"], context="fork"))
    assert result.returncode == 1 and "ForkAfterGLError" in result.stderr, result.stderr
    assert "vector_kwargs={'context': 'forkserver'}" in result.stderr
    result = run_python(render_first + ASYNC.format(ids=["DMC-cartpole-balance"], context="forkserver"))
    assert result.returncode == 0 and "done" in result.stdout, result.stderr
