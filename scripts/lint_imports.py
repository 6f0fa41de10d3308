"""Check the import contracts of pyproject.toml ([tool.importlinter]) with import-linter.

import-linter finds a package's modules on disk under one directory, but the project's subpackages
live in folders of their own (`server/` is `flowpolicy.server`, [tool.setuptools.package-dir]). So
this builds that `flowpolicy/` directory out of symbolic links in a temporary folder, puts it first
on PYTHONPATH and runs `lint-imports`. Exit status: lint-imports' own (0: every contract kept).

    python scripts/lint_imports.py              # from anywhere in the checkout
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent


def package_dirs(root: Path = ROOT) -> dict[str, Path]:
    """{"flowpolicy.server": <root>/server, ...} from pyproject.toml."""
    cfg = tomllib.loads((root / "pyproject.toml").read_text())
    return {name: root / folder for name, folder in cfg["tool"]["setuptools"]["package-dir"].items()}


def build_tree(dest: Path, dirs: dict[str, Path]) -> Path:
    """dest/flowpolicy/... with each subpackage a link to its folder -> dest (for PYTHONPATH)."""
    top = dest / "flowpolicy"
    top.mkdir(parents=True)
    for f in dirs["flowpolicy"].glob("*.py"):
        (top / f.name).symlink_to(f)
    for name, folder in dirs.items():
        if name != "flowpolicy":
            (top / name.split(".", 1)[1]).symlink_to(folder, target_is_directory=True)
    return dest


def lint(root: Path = ROOT, dirs: dict[str, Path] | None = None) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as tmp:
        tree = build_tree(Path(tmp), dirs or package_dirs(root))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")])}
        lint_imports = Path(sys.executable).with_name("lint-imports")
        cmd = [str(lint_imports) if lint_imports.exists() else "lint-imports", str(root / "pyproject.toml"),
               "--no-cache"]
        return subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)


if __name__ == "__main__":
    r = lint()
    sys.stdout.write(r.stdout)
    sys.stderr.write(r.stderr)
    sys.exit(r.returncode)
