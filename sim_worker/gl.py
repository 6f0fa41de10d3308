"""Headless OpenGL selection for MuJoCo rendering: EGL, else OSMesa.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, so the choice has to be made
before that import. ``select_gl()`` probes the system libraries with ctypes (no mujoco import):
EGL counts only if a device display actually initialises (MuJoCo's EGL backend renders on an EGL
device, and a bare libEGL without a Mesa driver has none); OSMesa counts if ``libOSMesa`` loads.
A user who sets ``MUJOCO_GL`` themselves gets that backend, checked the same way.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# Debian packages that provide each backend (the names .ci/run and the Dockerfile install).
EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"
OSMESA_PACKAGES = "libosmesa6"

_EGL_PLATFORM_DEVICE_EXT = 0x313F
_EGL_TRUE = 1


class GLUnavailableError(RuntimeError):
    """No headless OpenGL backend works; str() is one line naming the packages to install."""


def _load(names: tuple[str, ...]):
    for name in names:
        try:
            return ctypes.CDLL(name)
        except OSError:
            continue
    return None


def egl_works(lib_names: tuple[str, ...] = ("libEGL.so.1", "libEGL.so")) -> bool:
    """True if an EGL device display initialises (what mujoco.egl needs)."""
    lib = _load(lib_names)
    if lib is None:
        return False
    try:
        get_proc = lib.eglGetProcAddress
        get_proc.restype = ctypes.c_void_p
        get_proc.argtypes = [ctypes.c_char_p]
        query_ptr = get_proc(b"eglQueryDevicesEXT")
        display_ptr = get_proc(b"eglGetPlatformDisplayEXT")
        if not query_ptr or not display_ptr:
            return False
        query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
                                 ctypes.POINTER(ctypes.c_int))(query_ptr)
        get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p,
                                       ctypes.c_void_p)(display_ptr)
        devices = (ctypes.c_void_p * 8)()
        count = ctypes.c_int(0)
        if query(8, devices, ctypes.byref(count)) != _EGL_TRUE or count.value == 0:
            return False
        lib.eglInitialize.restype = ctypes.c_uint
        lib.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        for i in range(count.value):
            display = get_display(_EGL_PLATFORM_DEVICE_EXT, devices[i], None)
            if display and lib.eglInitialize(display, None, None) == _EGL_TRUE:
                # No eglTerminate: a device display is one per process, and terminating it would
                # pull it from under any MuJoCo context already rendering on it. MuJoCo initialises
                # the same display again, which EGL treats as a no-op.
                return True
        return False
    except (AttributeError, OSError):
        return False


def osmesa_works(lib_names: tuple[str, ...] = ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")) -> bool:
    """True if libOSMesa loads and exports a context constructor."""
    lib = _load(lib_names)
    return lib is not None and hasattr(lib, "OSMesaCreateContextExt")


def select_gl(
    *,
    egl_libs: tuple[str, ...] = ("libEGL.so.1", "libEGL.so"),
    osmesa_libs: tuple[str, ...] = ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"),
    environ: dict | None = None,
) -> str:
    """Choose and set the MuJoCo GL backend; returns "egl" or "osmesa".

    Raises GLUnavailableError (one line naming the Debian packages) when neither works, or when the
    backend the user forced through MUJOCO_GL does not work. Once mujoco is imported the choice is
    fixed, so the value already in effect is returned unchanged.
    """
    env = os.environ if environ is None else environ
    if "mujoco" in sys.modules and environ is None:
        # Too late to choose: mujoco fixed its backend when it was imported.
        current = env.get("MUJOCO_GL", "").strip().lower()
        if current in ("egl", "osmesa") or env.get("DISPLAY"):
            return current or "glfw"
        raise GLUnavailableError(
            "mujoco was imported before flowpolicy.sim_worker could choose a headless GL backend: set "
            "MUJOCO_GL=egl (or osmesa) in the environment, or import flowpolicy.sim_worker first")
    forced = env.get("MUJOCO_GL", "").strip().lower()
    if forced == "egl":
        if not egl_works(egl_libs):
            raise GLUnavailableError(
                f"MUJOCO_GL=egl but no EGL device initialises; install the Debian packages "
                f"{EGL_PACKAGES}, or set MUJOCO_GL=osmesa (package {OSMESA_PACKAGES})")
        return "egl"
    if forced == "osmesa":
        if not osmesa_works(osmesa_libs):
            raise GLUnavailableError(
                f"MUJOCO_GL=osmesa but libOSMesa cannot be loaded; install the Debian package "
                f"{OSMESA_PACKAGES}")
        env.setdefault("PYOPENGL_PLATFORM", "osmesa")
        return "osmesa"
    if forced:
        raise GLUnavailableError(
            f"MUJOCO_GL={forced!r} cannot render headless; unset it or use egl / osmesa")
    if egl_works(egl_libs):
        env["MUJOCO_GL"] = "egl"
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        return "egl"
    if osmesa_works(osmesa_libs):
        env["MUJOCO_GL"] = "osmesa"
        env["PYOPENGL_PLATFORM"] = "osmesa"
        return "osmesa"
    raise GLUnavailableError(
        f"no headless OpenGL for MuJoCo: install the Debian packages {EGL_PACKAGES} (EGL) "
        f"or {OSMESA_PACKAGES} (OSMesa)")


_selected: str | None = None
_error: GLUnavailableError | None = None


def ensure_gl() -> str:
    """select_gl() once per process; re-raises its GLUnavailableError on every later call."""
    global _selected, _error
    if _selected is None and _error is None:
        try:
            _selected = select_gl()
        except GLUnavailableError as e:
            _error = e
    if _error is not None:
        raise _error
    return _selected or ""
