"""Headless OpenGL for MuJoCo: pick a backend before MuJoCo loads, and render frames fast.

MuJoCo and dm_control read ``MUJOCO_GL`` once, when they are imported, so the env modules
(``wrappers.dmc``, ``wrappers.metaworld_env``) call :func:`prepare_simulator` before they import
either; ``import wrappers`` itself loads no simulator. Each backend is probed in a short
subprocess: a broken driver cannot crash this process, and no Mesa/LLVM library is loaded here
before ``triton`` (see :func:`preimport_triton`). The choice is written to ``os.environ``, so
child processes inherit it and skip the probe.
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import subprocess
import sys
import weakref
from collections.abc import Callable, Mapping, MutableMapping
from typing import Any

import numpy as np

DEBIAN_PACKAGES = {"egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1", "osmesa": "libosmesa6"}
"""Debian/Ubuntu packages that provide each headless backend."""

_EGL_PROBE = """
import ctypes
egl = ctypes.CDLL("libEGL.so.1")
for name in ("libOpenGL.so.0", "libGL.so.1"):
    try:
        ctypes.CDLL(name)
        break
    except OSError:
        pass
else:
    raise SystemExit("no libOpenGL.so.0 or libGL.so.1")
p = ctypes.c_void_p
egl.eglGetProcAddress.restype = p
egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(p), ctypes.POINTER(ctypes.c_int))(
    egl.eglGetProcAddress(b"eglQueryDevicesEXT"))
get_display = ctypes.CFUNCTYPE(p, ctypes.c_uint, p, p)(egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT"))
egl.eglInitialize.argtypes = [p, p, p]
egl.eglChooseConfig.argtypes = [p, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(p), ctypes.c_int,
                                ctypes.POINTER(ctypes.c_int)]
egl.eglCreateContext.restype = p
egl.eglCreateContext.argtypes = [p, p, p, p]
devices, n = (p * 16)(), ctypes.c_int()
if not query(16, devices, ctypes.byref(n)):
    raise SystemExit("eglQueryDevicesEXT failed")
for i in range(n.value):  # as mujoco.egl does: a display on a device (EGL_PLATFORM_DEVICE_EXT)
    display = get_display(0x313F, devices[i], None)
    if not display or not egl.eglInitialize(display, None, None):
        continue
    # EGL_SURFACE_TYPE: EGL_PBUFFER_BIT, EGL_RENDERABLE_TYPE: EGL_OPENGL_BIT, EGL_NONE
    attributes, config, found = (ctypes.c_int * 5)(0x3033, 0x1, 0x3040, 0x8, 0x3038), p(), ctypes.c_int()
    egl.eglChooseConfig(display, attributes, ctypes.byref(config), 1, ctypes.byref(found))
    egl.eglBindAPI(0x30A2)  # EGL_OPENGL_API
    if found.value and egl.eglCreateContext(display, config, None, None):
        raise SystemExit(0)
raise SystemExit("no EGL device can create an OpenGL context")
"""

_OSMESA_PROBE = """
import ctypes
for name in ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"):
    try:
        osmesa = ctypes.CDLL(name)
        break
    except OSError:
        pass
else:
    raise SystemExit("no libOSMesa")
osmesa.OSMesaCreateContextExt.restype = ctypes.c_void_p
osmesa.OSMesaCreateContextExt.argtypes = [ctypes.c_uint, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_void_p]
if not osmesa.OSMesaCreateContextExt(0x1908, 24, 8, 0, None):  # OSMESA_RGBA
    raise SystemExit("OSMesaCreateContextExt failed")
"""


def _probe(code: str) -> bool:
    """Whether ``code`` exits 0 in a fresh, isolated interpreter (a crash there is a ``False`` here)."""
    try:
        result = subprocess.run([sys.executable, "-I", "-S", "-c", code], capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0


def probe_egl() -> bool:
    """Whether an EGL device display can create an OpenGL context (what ``MUJOCO_GL=egl`` needs)."""
    return _probe(_EGL_PROBE)


def probe_osmesa() -> bool:
    """Whether libOSMesa can create a context (what ``MUJOCO_GL=osmesa`` needs)."""
    return _probe(_OSMESA_PROBE)


DEFAULT_PROBES: dict[str, Callable[[], bool]] = {"egl": probe_egl, "osmesa": probe_osmesa}
"""Headless backends in order of preference (EGL is about 20% faster than OSMesa on llvmpipe)."""


class HeadlessGLError(RuntimeError):
    """No OpenGL backend for MuJoCo works on this machine."""


def no_backend_message(tried: list[str]) -> str:
    """The error text when no backend works: the packages to install, and ``MUJOCO_GL``.

    :param tried: the backends that were probed, e.g. ``["egl", "osmesa"]``.
    """
    hints = "\n".join(f"  {name}: apt-get install {DEBIAN_PACKAGES.get(name, '...')}" for name in tried)
    return (
        f"No headless OpenGL backend for MuJoCo works here (tried {', '.join(tried)}). Install one:\n"
        f"{hints}\nthen run again, or set MUJOCO_GL (egl, osmesa or glfw) yourself."
    )


def select_gl_backend(
    environ: MutableMapping[str, str] | None = None,
    probes: Mapping[str, Callable[[], bool]] | None = None,
) -> str:
    """Choose MuJoCo's OpenGL backend and write it to ``MUJOCO_GL`` and ``PYOPENGL_PLATFORM``.

    An ``MUJOCO_GL`` that is already set is kept. Otherwise the first backend whose probe succeeds
    is chosen (EGL, then OSMesa; a ``PYOPENGL_PLATFORM`` already set is tried first), and ``glfw``
    when neither works but a display exists.

    :param environ: the environment to read and update (default ``os.environ``).
    :param probes: backend name -> callable returning whether it works, in order of preference
        (default :data:`DEFAULT_PROBES`).

    :return: The backend name, e.g. ``"egl"``.

    :raises HeadlessGLError: no backend works; the message names the Debian packages to install.
    """
    environ = os.environ if environ is None else environ
    probes = DEFAULT_PROBES if probes is None else probes
    backend = environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        platform = environ.get("PYOPENGL_PLATFORM", "").strip().lower()
        order = sorted(probes, key=lambda name: name != platform)  # stable: keeps the others' order
        backend = next((name for name in order if probes[name]()), "")
        if not backend and (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY")):
            backend = "glfw"
        if not backend:
            raise HeadlessGLError(no_backend_message(list(order)))
        environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


GL_BACKEND: str | None = None
"""The backend :func:`configure_gl` chose (``None`` before it runs or when none works)."""
_GL_ERROR: HeadlessGLError | None = None
_CONFIGURED = False


def configure_gl() -> str | None:
    """Select the backend for this process, as ``import wrappers`` does before MuJoCo is imported.

    When MuJoCo or dm_control were imported earlier with ``MUJOCO_GL`` unset, they chose GLFW,
    which needs a display; they are pointed at the chosen headless backend instead. When no
    backend works the error is kept and raised by the first :class:`FrameRenderer`, so code that
    never renders (loading a checkpoint, say) still imports.

    :return: The chosen backend, or ``None`` when none works.
    """
    global GL_BACKEND, _GL_ERROR, _CONFIGURED
    _CONFIGURED = True
    early = not os.environ.get("MUJOCO_GL") and ("mujoco" in sys.modules or "dm_control._render" in sys.modules)
    try:
        GL_BACKEND, _GL_ERROR = select_gl_backend(), None
    except HeadlessGLError as error:
        GL_BACKEND, _GL_ERROR = None, error
    if early and GL_BACKEND in ("egl", "osmesa"):
        _repoint_early_imports(GL_BACKEND)
    return GL_BACKEND


def _repoint_early_imports(backend: str) -> None:
    """Make an already imported MuJoCo / dm_control create ``backend`` contexts instead of GLFW ones."""
    import warnings

    platform = sys.modules.get("OpenGL.platform")
    if platform is not None and not type(platform.PLATFORM).__name__.lower().startswith(backend):
        warnings.warn(
            f"PyOpenGL was loaded for {type(platform.PLATFORM).__name__} before wrappers chose MUJOCO_GL={backend}; "
            "rendering may fail. Import wrappers first or set MUJOCO_GL.",
            stacklevel=3,
        )
        return
    if "mujoco" in sys.modules:
        import mujoco.gl_context

        mujoco.gl_context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext
    dm_render = sys.modules.get("dm_control._render")
    if dm_render is not None:
        dm_render.Renderer = getattr(dm_render, f"_import_{backend}")()
        dm_render.BACKEND, dm_render.USING_GPU = backend, backend == "egl"


def preimport_triton() -> None:
    """Import ``triton`` (when installed) before any Mesa library is loaded.

    With PyPI's CUDA torch (which ships triton), importing triton after Mesa's EGL/LLVM libraries
    are loaded segfaults, context or not; torch imports it late by itself (e.g. at the first
    ``torch.optim.Adam`` step), and ``import dm_control.suite`` or a first ``mujoco.Renderer`` load
    Mesa. Imported first, both live side by side.
    """
    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def prepare_simulator() -> str | None:
    """What must run before dm_control, Meta-world or a MuJoCo renderer load: triton, then ``MUJOCO_GL``.

    Idempotent and cheap after the first call (the env modules call it at import).

    :return: The GL backend (:data:`GL_BACKEND`), or ``None`` when none works.
    """
    preimport_triton()
    return configure_gl() if not _CONFIGURED else GL_BACKEND


def check_gl() -> None:
    """Raise :class:`HeadlessGLError` (what to install) when no backend works and ``MUJOCO_GL`` is unset."""
    prepare_simulator()
    if _GL_ERROR is not None and not os.environ.get("MUJOCO_GL"):
        raise _GL_ERROR


def find_camera(model: Any, camera: int | str) -> int:
    """The id of ``camera`` (an id, a name, or -1: MuJoCo's free camera) in ``model``; a ValueError naming its
    cameras if it has no such camera."""
    import mujoco

    camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) if isinstance(camera, str) else camera
    if not -1 <= camera_id < model.ncam:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"Unknown camera {camera!r}: this model has cameras {names} (ids 0-{model.ncam - 1}).")
    return camera_id


_LIVE: weakref.WeakSet[FrameRenderer] = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_all() -> None:
    """Free the GL contexts still open, before MuJoCo's own exit hook tears EGL down."""
    for renderer in list(_LIVE):
        renderer.close()


class FrameRenderer:
    """One reused ``mujoco.Renderer`` that renders one camera of a model at one size.

    :param model: the ``mujoco.MjModel`` to render.
    :param size: frame height and width in pixels.
    :param camera: camera id or name; -1 is MuJoCo's free camera.
    :param fast: turn off shadows, reflections and multi-sample anti-aliasing (much faster with
        software rendering); the model itself is left as it was.
    """

    def __init__(self, model: Any, size: int, camera: int | str = -1, fast: bool = True) -> None:
        global _ATEXIT_REGISTERED
        check_gl()
        import mujoco

        camera_id = find_camera(model, camera)
        self._camera = mujoco.MjvCamera()
        if camera_id == -1:
            mujoco.mjv_defaultFreeCamera(model, self._camera)
        else:
            self._camera.type, self._camera.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, camera_id
        global_ = model.vis.global_
        global_.offwidth, global_.offheight = max(global_.offwidth, size), max(global_.offheight, size)
        samples = model.vis.quality.offsamples
        if fast:
            model.vis.quality.offsamples = 0  # read only when the context is made
        try:
            self._renderer = mujoco.Renderer(model, size, size)
        finally:
            model.vis.quality.offsamples = samples
        if fast:
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        _LIVE.add(self)
        if not _ATEXIT_REGISTERED:  # after mujoco.egl's own hook, so that this one runs first
            atexit.register(_close_all)
            _ATEXIT_REGISTERED = True

    def render(self, data: Any) -> np.ndarray:
        """Render ``data`` (a ``mujoco.MjData`` of the model) as a new ``(size, size, 3)`` uint8 array."""
        self._renderer.update_scene(data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the GL context (safe to call twice)."""
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is not None:
            renderer.close()
