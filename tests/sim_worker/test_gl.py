"""Headless GL selection: EGL, else OSMesa, else one line naming the Debian packages."""

import os
import subprocess
import sys

import pytest

from flowpolicy.sim_worker.gl import GLUnavailableError, egl_works, osmesa_works, select_gl

pytestmark = pytest.mark.unit

MISSING = ("libdoes-not-exist.so.0",)


def test_this_machine_has_a_backend():
    assert egl_works() or osmesa_works()


def test_prefers_egl_then_osmesa():
    env = {}
    chosen = select_gl(environ=env)
    assert chosen == env["MUJOCO_GL"]
    assert chosen == ("egl" if egl_works() else "osmesa")
    if osmesa_works():
        env = {}
        assert select_gl(environ=env, egl_libs=MISSING) == "osmesa"
        assert env == {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}


def test_neither_backend_names_the_packages():
    with pytest.raises(GLUnavailableError) as e:
        select_gl(environ={}, egl_libs=MISSING, osmesa_libs=MISSING)
    msg = str(e.value)
    assert "\n" not in msg and "libegl1" in msg and "libosmesa6" in msg


def test_forced_backend_that_does_not_work():
    with pytest.raises(GLUnavailableError, match="libosmesa6"):
        select_gl(environ={"MUJOCO_GL": "osmesa"}, osmesa_libs=MISSING)
    with pytest.raises(GLUnavailableError, match="libegl1"):
        select_gl(environ={"MUJOCO_GL": "egl"}, egl_libs=MISSING)
    with pytest.raises(GLUnavailableError, match="glx"):
        select_gl(environ={"MUJOCO_GL": "glx"})


def test_mujoco_imported_first_gives_one_clear_line(tmp_path):
    """Without MUJOCO_GL and a display, importing mujoco first would fall back to GLFW and fail deep
    inside MuJoCo; the CLI turns that into one line."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    code = ("import mujoco, sys\n"
            "from flowpolicy.sim_worker.collect_cli import main\n"
            f"sys.exit(main(['--task', 'reach', '--episodes', '1', '--out', {str(tmp_path / 'x.zarr')!r}]))\n")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("fp-collect: error: mujoco was imported before") and "MUJOCO_GL=egl" in last
    assert "Traceback" not in r.stderr
