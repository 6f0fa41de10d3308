"""deploy/Dockerfile without a Docker engine: it installs what CI installs (.ci/run), in the same
order, copies everything `pip install .` needs, runs as a non-root user, and its health check
works against a real fp-serve."""

from __future__ import annotations

import fnmatch
import os
import subprocess
import sys
import tomllib

import pytest

from tests.deploy.deploy_support import DEPLOY, REPO, contract_flags, flags_in, free_port
from tests.deploy.shell_support import (apt_packages, exec_form, parse_dockerfile, pip_installs, project_path,
                                        run_commands, shell_commands)

DOCKERFILE = DEPLOY / "Dockerfile"
STAGES = {s.name: s for s in parse_dockerfile(DOCKERFILE.read_text())}
FINAL = ("cpu", "cuda")


def _chain(name: str) -> list:
    """The stage and its ancestors, root first."""
    chain = []
    while name in STAGES:
        chain.insert(0, STAGES[name])
        name = STAGES[name].base
    return chain


def _image_commands(target: str) -> list[list[str]]:
    return [c for stage in _chain(target) for c in run_commands(stage)]


@pytest.fixture(scope="module")
def ci_commands() -> list[list[str]]:
    # .ci/run runs scripts/test.sh, which installs through scripts/install.sh; CI must really call them.
    assert "scripts/test.sh" in (REPO / ".ci" / "run").read_text(), ".ci/run no longer runs scripts/test.sh"
    assert "scripts/install.sh" in (REPO / "scripts" / "test.sh").read_text(), "test.sh no longer runs install.sh"
    path = REPO / "scripts" / "install.sh"
    assert path.is_file(), "scripts/install.sh is missing: the Dockerfile's install steps are checked against it"
    return shell_commands(path.read_text())


def _installs_up_to_project(commands):
    """pip installs up to and including the one that installs the project (a local path)."""
    out = []
    for inst in pip_installs(commands):
        out.append(inst)
        if any(project_path(r) for r in inst.requirements):
            return out
    raise AssertionError(f"no `pip install <project path>` among {pip_installs(commands)}")


def test_has_cpu_and_cuda_targets_with_identical_tails():
    assert set(FINAL) <= set(STAGES)
    assert STAGES["cpu"].base == "torch-cpu" and STAGES["cuda"].base == "torch-cuda"
    # Same lines on different parents: a fix to one target cannot be forgotten in the other.
    assert STAGES["cpu"].instructions == STAGES["cuda"].instructions


@pytest.mark.parametrize("target", FINAL)
def test_pip_steps_match_ci(target, ci_commands):
    ci = _installs_up_to_project(ci_commands)
    image = _installs_up_to_project(_image_commands(target))
    assert len(image) == len(ci), f"CI runs {ci}, the {target} image {image}"
    for c, i in zip(ci, image):
        c_proj = [project_path(r) for r in c.requirements if project_path(r)]
        i_proj = [project_path(r) for r in i.requirements if project_path(r)]
        if c_proj:
            # CI: `pip install -e ".[dev]"`; the image: `pip install .` (not editable, no dev tools).
            assert i_proj and i_proj[0][0] == c_proj[0][0] and i_proj[0][1] <= c_proj[0][1], (c, i)
            assert not i.editable, "the image installs the project non-editable (its source is removed)"
        else:
            assert i.requirements == c.requirements, f"CI installs {c.requirements}, the {target} image {i.requirements}"


# Debian packages CI needs only to run the test suite, not to run the project.
CI_TEST_TOOLS = {"prometheus", "nodejs", "npm", "git", "ca-certificates", "curl", "kubectl"}


@pytest.mark.parametrize("target", FINAL)
def test_apt_packages_match_ci(target, ci_commands):
    ci = apt_packages(ci_commands)
    assert ci, "no `apt-get install` in scripts/install.sh"
    image = apt_packages(_image_commands(target))
    missing = ci - CI_TEST_TOOLS - image
    assert not missing, f"CI installs {sorted(missing)}, the {target} image does not"
    untested = image - ci
    assert not untested, f"the {target} image installs {sorted(untested)}, which CI never runs with"


def test_reads_the_ci_script_forms():
    commands = shell_commands('set -e\nsudo apt-get install -y --no-install-recommends a b \\\n c >/dev/null 2>&1\n'
                              '[ "$mode" = test ] && ensure_debs d   # scripts/python_env.sh\n'
                              'python -m pip install -q torch==2.13.0 && pip install -e ".[dev]"  # x\n')
    assert apt_packages(commands) == {"a", "b", "c", "d"}
    installs = pip_installs(commands)
    assert installs[0].requirements == ("torch==2.13.0",) and not installs[0].editable
    assert installs[1].editable and project_path(installs[1].requirements[0]) == (".", {"dev"})


def test_copies_everything_pip_install_needs():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    needed = {"pyproject.toml", pyproject["project"]["readme"]}
    needed |= {d.split("/")[0] for d in pyproject["tool"]["setuptools"]["package-dir"].values()}
    ignored = [line.strip() for line in (DEPLOY / "Dockerfile.dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")]
    for target in FINAL:
        copied = set()
        for rest in STAGES[target].all("COPY"):
            words = [w for w in rest.split() if not w.startswith("--")]
            for src in words[:-1]:
                assert (REPO / src).exists(), f"COPY {src}: no such file in the build context"
                assert not any(fnmatch.fnmatch(src, pat) for pat in ignored), f"{src} is dockerignored"
                copied.add(src.rstrip("/"))
        assert needed <= copied, f"{target}: pip install . also needs {sorted(needed - copied)}"


@pytest.mark.parametrize("target", FINAL)
def test_runs_as_non_root_with_fp_serve_entry_point(target):
    stage = STAGES[target]
    user = stage.all("USER")[-1].split(":")[0]
    assert user.isdigit() and int(user) != 0, "numeric non-root uid (Kubernetes runAsNonRoot checks it)"
    entry = exec_form(stage.all("ENTRYPOINT")[-1])
    cmd = exec_form(stage.all("CMD")[-1])
    assert entry[0] == "fp-serve"
    assert set(flags_in(entry + cmd)) <= contract_flags()
    exposed = {int(p) for rest in stage.all("EXPOSE") for p in rest.split()}
    # 7447: the zenoh port that compose and Kubernetes open with --zenoh-listen tcp/0.0.0.0:7447.
    assert {int(entry[entry.index("--port") + 1]), int(entry[entry.index("--metrics-port") + 1]), 7447} == exposed


def _healthcheck() -> list[str]:
    rest = STAGES["cpu"].all("HEALTHCHECK")[-1]
    return exec_form(rest[rest.index("CMD") + 3:].strip())


def test_healthcheck_passes_on_a_serving_fp_serve(fp_serve):
    _, ready = fp_serve
    cmd = _healthcheck()
    assert cmd[:2] == ["python", "-c"]
    env = dict(os.environ, FP_HEALTH_ADDR=f"127.0.0.1:{ready['port']}")
    result = subprocess.run([sys.executable, *cmd[1:]], env=env, capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr


def test_healthcheck_fails_without_a_server():
    env = dict(os.environ, FP_HEALTH_ADDR=f"127.0.0.1:{free_port()}")  # nothing listens there
    result = subprocess.run([sys.executable, *_healthcheck()[1:]], env=env, capture_output=True, text=True,
                            timeout=30)
    assert result.returncode != 0
