"""Dockerfile and shell-script readers for the deploy tests (no Docker engine needed).

A Dockerfile reader (continuations, comments, JSON and shell forms, stages) and a reader of shell
scripts such as .ci/run, reduced to what they install: pip requirements and Debian packages.
"""

from __future__ import annotations

import json
import re
import shlex
from dataclasses import dataclass, field


# ---- Dockerfile -----------------------------------------------------------------------------------


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[tuple[str, str]] = field(default_factory=list)  # (KEYWORD, rest of line)

    def all(self, keyword: str) -> list[str]:
        return [rest for k, rest in self.instructions if k == keyword]


def parse_dockerfile(text: str) -> list[Stage]:
    """Stages of a Dockerfile: continuation lines joined, comment lines dropped."""
    logical, current = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("#") or (not line and not current):
            continue
        if line.endswith("\\"):
            current += line[:-1].rstrip() + " "
            continue
        logical.append((current + line).strip())
        current = ""
    stages: list[Stage] = []
    for line in logical:
        keyword, _, rest = line.partition(" ")
        keyword, rest = keyword.upper(), rest.strip()
        if keyword == "FROM":
            parts = [p for p in rest.split() if not p.startswith("--")]
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else None
            stages.append(Stage(base=parts[0], name=name))
        elif stages:
            stages[-1].instructions.append((keyword, rest))
    return stages


def exec_form(rest: str) -> list[str]:
    """The argument list of an exec-form (JSON array) instruction."""
    value = json.loads(rest)
    if not (isinstance(value, list) and all(isinstance(x, str) for x in value)):
        raise ValueError(f"not an exec-form array: {rest}")
    return value


def run_commands(stage: Stage) -> list[list[str]]:
    """Every simple command of a stage's RUN lines (split on && and ;), mount flags dropped."""
    commands = []
    for rest in stage.all("RUN"):
        rest = re.sub(r"^(--\S+\s+)+", "", rest)
        commands.extend(shell_commands(rest))
    return commands


# ---- shell scripts --------------------------------------------------------------------------------


# `>/dev/null`, `2>&1`, `> log`, `< in`: where output goes, not what runs.
_REDIRECT = re.compile(r"(?<=\s)\d*(?:>>?|<)\s*(?:&\d+|[^\s;&|]+)")


def shell_commands(script: str) -> list[list[str]]:
    """Simple commands of a shell text: continuations joined, comments dropped, split on && ; |."""
    joined = re.sub(r"\\\n", " ", script)
    commands = []
    for line in joined.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        line = _REDIRECT.sub(" ", line)
        lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|")
        lexer.whitespace_split = True
        lexer.commenters = "#"
        words: list[str] = []
        for token in lexer:
            if token in {";", "&&", "||", "|", "&"}:
                if words:
                    commands.append(words)
                words = []
            else:
                words.append(token)
        if words:
            commands.append(words)
    return [strip_env_prefix(c) for c in commands]


def strip_env_prefix(words: list[str]) -> list[str]:
    """Drop leading VAR=value assignments and `sudo`/`python -m` wrappers around a command."""
    i = 0
    while i < len(words) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", words[i]):
        i += 1
    words = words[i:]
    if words[:1] == ["sudo"]:
        words = words[1:]
    if len(words) >= 3 and re.fullmatch(r"python[0-9.]*", words[0]) and words[1] == "-m":
        words = words[2:]
    return words


# Options that change where or how quietly pip installs, not what.
_PIP_VALUE_OPTIONS = {"--index-url", "-i", "--extra-index-url", "--find-links", "-f", "--cache-dir",
                      "--progress-bar", "--root-user-action"}


@dataclass(frozen=True)
class PipInstall:
    requirements: tuple[str, ...]  # e.g. ("torch==2.13.0",) or (".[dev]",)
    editable: bool


def pip_installs(commands: list[list[str]]) -> list[PipInstall]:
    """The `pip install` commands among `commands`, reduced to what they install."""
    out = []
    for words in commands:
        if len(words) < 2 or not re.fullmatch(r"pip[0-9.]*", words[0]) or words[1] != "install":
            continue
        reqs, editable, skip = [], False, False
        for w in words[2:]:
            if skip:
                skip = False
            elif w in {"-e", "--editable"}:
                editable = True
            elif w in _PIP_VALUE_OPTIONS:
                skip = True
            elif not w.startswith("-"):
                reqs.append(w)
        out.append(PipInstall(tuple(reqs), editable))
    return out


def apt_packages(commands: list[list[str]]) -> set[str]:
    """Packages named by `apt-get install` / `apt install` commands, or by scripts/python_env.sh's
    `ensure_debs` (which installs those of its packages that are missing)."""
    pkgs = set()
    for words in commands:
        if len(words) >= 2 and words[0] in {"apt-get", "apt"} and "install" in words:
            pkgs |= {w for w in words[words.index("install") + 1:] if not w.startswith("-")}
        elif words[:1] == ["ensure_debs"]:
            pkgs |= set(words[1:])
    return pkgs


def project_path(requirement: str) -> tuple[str, set[str]] | None:
    """('.', {'dev'}) for a local-path requirement like `.[dev]`; None for a registry package."""
    m = re.fullmatch(r"""["']?(\.{1,2}(?:/[^\[\]"']*)?)(?:\[([^\]]*)\])?["']?""", requirement)
    if not m:
        return None
    path = m.group(1).rstrip("/") or "."
    return path, {x.strip() for x in (m.group(2) or "").split(",") if x.strip()}
