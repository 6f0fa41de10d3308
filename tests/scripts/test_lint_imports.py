"""scripts/lint_imports.py: the import contracts of pyproject.toml hold, and a broken one is caught."""

import importlib.util
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("lint_imports", ROOT / "scripts" / "lint_imports.py")
lint_imports = importlib.util.module_from_spec(spec)
spec.loader.exec_module(lint_imports)

pytestmark = pytest.mark.unit


def test_every_import_contract_is_kept():
    r = lint_imports.lint()
    assert r.returncode == 0, r.stdout + r.stderr
    assert "6 kept, 0 broken" in r.stdout


@pytest.mark.parametrize("package,line,contract", [
    ("policy", "import flowpolicy.sim_worker.tasks", "Layers"),
    ("policy", "import grpc", "The policy knows no transport"),
    ("client", "import torch", "The client needs no torch"),
    ("server", "import flowpolicy.client.errors", "The server imports no client"),
])
def test_an_upward_or_forbidden_import_breaks_its_contract(tmp_path, package, line, contract):
    dirs = lint_imports.package_dirs()
    copy = tmp_path / package
    shutil.copytree(dirs[f"flowpolicy.{package}"], copy, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "stray.py").write_text(line + "\n")
    r = lint_imports.lint(dirs={**dirs, f"flowpolicy.{package}": copy})
    assert r.returncode == 1
    broken = [ln for ln in r.stdout.splitlines() if ln.rstrip().endswith("BROKEN")]
    assert any(ln.startswith(contract) for ln in broken), r.stdout
