"""scripts/check_install.py decides whether the install scripts install anything: it must see the project
and its dev extra where they are installed, and say what is missing where they are not."""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "check_install.py"


def _run(python: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([python, str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def test_the_test_environment_has_everything():
    # the suite runs where scripts/install.sh installed the project with its dev extra
    r = _run(sys.executable, "--extra", "dev")
    assert r.returncode == 0 and r.stdout == "", r.stdout + r.stderr


@pytest.mark.skipif(not Path("/usr/bin/python3").exists(), reason="no system Python here")
def test_a_bare_system_python_lacks_the_project():
    r = subprocess.run(["/usr/bin/python3", "-I", str(SCRIPT), "--extra", "dev"], capture_output=True, text=True,
                       timeout=60)
    if r.returncode == 0:
        pytest.skip("the system Python has the project installed from this checkout")
    assert r.returncode == 1
    assert r.stdout.startswith("missing: flowpolicy-serving (") and r.stdout.count("\n") == 1


def test_an_unknown_extra_is_one_line():
    r = _run(sys.executable, "--extra", "nope")
    assert r.returncode == 1 and r.stderr.strip().startswith("check_install: error: pyproject.toml has no extra 'nope'")
    assert "Traceback" not in r.stderr
