"""Whether the running interpreter has the project installed as pyproject.toml asks for.

    python scripts/check_install.py [--extra dev]

Exit 0 when the project is installed from this checkout and every requirement of pyproject.toml (and of the
named extras) is installed at a version it allows; otherwise exit 1 and print, on one line, what is missing.
Standard library only (tomllib, importlib.metadata) up to the point where the project is known to be
installed; requirement markers and version ranges are then read with `packaging`, a dependency of the project.
"""
from __future__ import annotations

import argparse
import json
import sys
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DIST = "flowpolicy-serving"


def requirements(extras: list[str]) -> list[tuple[str, str]]:
    """(requirement, extra) pairs: from pyproject.toml, or on Python 3.10 (no tomllib) from the installed
    project's metadata, which is pyproject.toml as it was at install time."""
    try:
        import tomllib
    except ImportError:
        return [(r, e) for e in ["", *extras] for r in metadata.requires(DIST) or []]
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    groups = project.get("optional-dependencies", {})
    reqs = [(r, "") for r in project["dependencies"]]
    for extra in extras:
        if extra not in groups:
            raise SystemExit(f"check_install: error: pyproject.toml has no extra {extra!r} ({', '.join(groups)})")
        reqs += [(r, extra) for r in groups[extra]]
    return reqs


def installed_from_here() -> str | None:
    """None when the project is installed (editable) from this checkout, else why not."""
    try:
        dist = metadata.distribution(DIST)
    except metadata.PackageNotFoundError:
        return f"{DIST} (not installed)"
    url = json.loads(dist.read_text("direct_url.json") or "{}").get("url", "")
    if url.rstrip("/") != ROOT.as_uri():
        return f"{DIST} (installed from {url or 'a package index'}, not from {ROOT})"
    return None


def missing(extras: list[str]) -> list[str]:
    gap = installed_from_here()
    if gap:
        return [gap]
    try:
        from packaging.requirements import Requirement
    except ImportError:
        return ["packaging"]
    out = []
    for text, extra in requirements(extras):
        req = Requirement(text)
        if req.marker is not None and not req.marker.evaluate({"extra": extra}):
            continue
        try:
            version = metadata.version(req.name)
        except metadata.PackageNotFoundError:
            out.append(f"{req} (not installed)")
            continue
        if not req.specifier.contains(version, prereleases=True):
            out.append(f"{req} (found {version})")
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--extra", action="append", default=[], help="also check this optional-dependency group")
    args = p.parse_args()
    gaps = missing(args.extra)
    if gaps:
        print("missing: " + "; ".join(gaps))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
