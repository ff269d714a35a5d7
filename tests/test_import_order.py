"""Import orders people use, each in a fresh interpreter, then an env step and an Adam step.

With the torch that ``pip install`` picks by default (a CUDA build that ships triton), importing triton after
Mesa's EGL/LLVM libraries are loaded segfaults (exit 139, no output). These runs must exit 0 whatever the
order of the imports; and importing the package, or ``vmbrl3 --help``, must load no simulator at all.
"""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # a fresh interpreter each

SIMULATORS = ("mujoco", "dm_control", "metaworld", "OpenGL")

STEP_AND_ADAM = """
import gymnasium as gym
env = gym.make("DMC-cartpole-swingup")
obs, _ = env.reset(seed=0)
obs, *_ = env.step(env.action_space.sample())
net = torch.nn.Conv2d(3, 4, 4, 2)
optimizer = torch.optim.Adam(net.parameters())
net(torch.as_tensor(obs).permute(2, 0, 1)[None].float()).mean().backward()
optimizer.step()
env.close()
print("ok")
"""


def run_python(code: str, timeout: float = 180) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["OMP_NUM_THREADS"] = "1"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    "imports",
    [
        "import torch\nimport wrappers",
        "import stable_baselines3, torch\nimport wrappers",
        "import wrappers\nimport torch",
        "import vmbrl3_sb3\nimport torch",
        "import torch\nfrom vmbrl3_sb3 import VMBRL3",
    ],
    ids=["torch-first", "sb3-first", "wrappers-first", "vmbrl3_sb3-first", "agent-class"],
)
def test_any_import_order_steps_an_env_and_an_optimizer(imports):
    result = run_python(imports + "\n" + STEP_AND_ADAM)
    assert result.returncode == 0 and result.stdout.strip() == "ok", (result.returncode, result.stderr[-2000:])


def loaded_after(code: str) -> list[str]:
    result = run_python(code + "\nimport sys\nprint(sorted({m.split('.')[0] for m in sys.modules}))")
    assert result.returncode == 0, result.stderr[-2000:]
    return eval(result.stdout.strip().splitlines()[-1])  # noqa: S307 (our own printed list)


@pytest.mark.parametrize(
    "code",
    [
        "import wrappers",
        "import vmbrl3_sb3",
        "import vmbrl3_sb3.agent.behavior",
        "from vmbrl3_sb3.app.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass",
    ],
    ids=["wrappers", "vmbrl3_sb3", "behavior", "cli-help"],
)
def test_importing_the_package_loads_no_simulator(code):
    loaded = loaded_after(code)
    assert not set(SIMULATORS) & set(loaded), sorted(set(SIMULATORS) & set(loaded))
    assert "triton" not in loaded


def test_ids_are_registered_without_a_simulator():
    loaded = loaded_after(
        "import gymnasium as gym, wrappers\n"
        "assert 'DMC-cheetah-run' in gym.registry and 'MW-drawer-open' in gym.registry\n"
        "assert len(wrappers.DMC_IDS) == 51 and len(wrappers.MW_IDS) == 50"
    )
    assert not set(SIMULATORS) & set(loaded)


def test_the_static_task_lists_match_the_installed_simulators():
    from dm_control import suite
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    from wrappers.ids import DMC_TASKS, METAWORLD_TASKS

    assert list(DMC_TASKS) == list(suite.ALL_TASKS)
    assert METAWORLD_TASKS == [name.removesuffix("-v3") for name in ALL_V3_ENVIRONMENTS]
