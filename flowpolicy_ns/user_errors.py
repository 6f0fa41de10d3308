"""One line and exit status 2 for every error a user can cause, in every command-line tool.

    with user_errors("fp-eval"):
        ...                      # a bad path, a bad checkpoint, an unknown task, a server that is down
    return fail("fp-eval", "--episodes must be >= 1")

Status 2 is a usage error (argparse's own), 130 an interrupt (Ctrl-C), 1 a run that went wrong
without being the user's fault (e.g. fewer demonstrations kept than asked for).
"""

from __future__ import annotations

import contextlib
import sys

USAGE = 2
INTERRUPTED = 130

# Errors a user can cause, by module: looked up only in modules already imported (an error class
# cannot have been raised by a module nobody imported), so a tool never imports torch or a simulator
# just for this, and this module imports no package of the project.
_USER_ERRORS = {
    "flowpolicy.sim_worker.tasks": ("TaskError",),
    "flowpolicy.sim_worker.gl": ("GLUnavailableError",),
    "flowpolicy.sim_worker.camera": ("CameraError",),
    "flowpolicy.sim_worker.runner": ("PolicyOutputError",),
    "flowpolicy.policy.dataset": ("DatasetError",),
    "flowpolicy.policy.checkpoint": ("CheckpointError",),
    "flowpolicy.client.errors": ("PolicyError",),
    "flowpolicy.server.auth": ("TokenFileError",),
    "flowpolicy.server.app": ("ServeError",),
}


def fail(prog: str, message: str, code: int = USAGE) -> int:
    """Print `prog: error: message` on stderr -> the exit status to return."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def _user_error_types() -> tuple[type, ...]:
    types: list[type] = [FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, ValueError]
    for module, names in _USER_ERRORS.items():
        mod = sys.modules.get(module)
        types += [getattr(mod, n) for n in names if mod is not None and hasattr(mod, n)]
    return tuple(types)


@contextlib.contextmanager
def user_errors(prog: str):
    """A user's error leaving the block becomes one line on stderr and exit status 2; Ctrl-C exits 130."""
    try:
        yield
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        raise SystemExit(INTERRUPTED) from None
    except _user_error_types() as e:
        text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SystemExit(fail(prog, text)) from None
