"""fp-serve --models-dir DIR: serve every checkpoint in DIR and follow its changes while serving.

Each `NAME.pt` in DIR is model NAME (names starting with '.' are skipped). The rule for writers: write
the file under another name (one starting with '.', or elsewhere on the same filesystem), then rename
it into place, one atomic step:

    cp door-open.pt DIR/.door-open.pt.tmp && mv DIR/.door-open.pt.tmp DIR/door-open.pt

The watcher polls DIR every `poll_s` and also never reads a file before it has looked the same (size,
modification time, inode) on two polls in a row, so a file copied in place is read only after the copy
stopped changing. A new or changed file is loaded on a worker thread with the start-up checks (header
bounds, weights, warm-up, the ONNX form checked against torch), then swapped in on the event loop: new
episodes get it, running ones finish on the version they started with. A file that fails is refused with
one log line and flowpolicy_model_loads_total{result="refused"}; whatever was served goes on. A removed
file's model is withdrawn: running episodes finish on it, new ones get NOT_FOUND. Putting an old file
back is a rollback (its content hash is its version).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from flowpolicy.policy.checkpoint import CheckpointError
from flowpolicy.server.engine import Engine
from flowpolicy.server.errors import NotFound
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.models import ServedModel, file_version
from flowpolicy.server.registry import MODEL_NAME, SpecChanged

log = logging.getLogger(__name__)

SUFFIX = ".pt"

# load(path, name) -> a loaded, warmed-up ServedModel, or an exception with a one-line message
Loader = Callable[[Path, str], ServedModel]


@dataclass
class _File:
    signature: tuple[int, int, int]  # (size, mtime_ns, inode)
    handled: bool = False             # loaded or refused at this signature


def checkpoint_files(root: Path) -> dict[str, Path]:
    """name -> path of every servable checkpoint in root."""
    out = {}
    for p in sorted(root.glob("*" + SUFFIX)):
        name = p.name[: -len(SUFFIX)]
        if not p.name.startswith(".") and MODEL_NAME.match(name) and p.is_file():
            out[name] = p
    return out


class ModelsDir:
    def __init__(self, root: Path, engine: Engine, load: Loader, *, metrics: ServerMetrics | None = None,
                 poll_s: float = 1.0):
        self.root, self.engine, self.load, self.metrics, self.poll_s = Path(root), engine, load, metrics, poll_s
        self._files: dict[str, _File] = {}
        self._loader = ThreadPoolExecutor(1, thread_name_prefix="models-dir")
        self._task: asyncio.Task | None = None
        self.swaps = 0  # versions swapped in while serving (tests and benchmarks read it)

    def watch(self, already_loaded: dict[str, tuple[int, int, int]]) -> None:
        """Start polling (on the engine's event loop); already_loaded: name -> signature() of each file
        loaded at start-up, taken before it was read (those are not loaded again unless they changed)."""
        for name, sig in already_loaded.items():
            self._files[name] = _File(sig, handled=True)
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self._loader.shutdown(wait=True, cancel_futures=True)

    async def _run(self) -> None:
        while True:
            try:
                await self.poll()
            except Exception:  # a watcher bug must not stop serving; it is logged and polling goes on
                log.exception("models dir %s: poll failed", self.root)
            await asyncio.sleep(self.poll_s)

    async def poll(self) -> None:
        """One look at the directory: load what is new and stable, withdraw what is gone."""
        present = checkpoint_files(self.root) if self.root.is_dir() else {}
        for name in set(self._files) - set(present):
            del self._files[name]
            try:
                versions = self.engine.registry.withdraw(name)
                log.info("models dir: %s removed; version(s) %s drain and unload", name, ", ".join(versions))
            except NotFound:
                pass
        for name, path in present.items():
            try:
                sig = signature(path)
            except OSError:  # renamed or removed between the listing and now
                continue
            seen = self._files.get(name)
            if seen is None or seen.signature != sig:
                self._files[name] = _File(sig)  # changed: wait for one more poll with the same signature
                log.debug("models dir: %s changed", path.name)
                continue
            if not seen.handled:
                seen.handled = True
                log.debug("models dir: loading %s", path.name)
                await self._load(name, path)

    async def _load(self, name: str, path: Path) -> None:
        loop = asyncio.get_running_loop()
        try:
            version = await loop.run_in_executor(self._loader, file_version, path)
            try:
                if self.engine.registry.current(name).version == version:
                    return  # touched, not changed
            except NotFound:
                pass
            model = await loop.run_in_executor(self._loader, self.load, path, name)
            spec = self.engine.add_model(model)
        except (CheckpointError, SpecChanged, ValueError, RuntimeError, OSError) as e:
            log.error("models dir: refused %s: %s", path.name, str(e).splitlines()[0] if str(e) else type(e).__name__)
            if self.metrics:
                self.metrics.model_load(name, loaded=False)
            return
        self.swaps += 1
        if self.metrics:
            self.metrics.model_load(name, loaded=True)
        log.info("models dir: %s version %s now serves new episodes", name, spec.version)


def signature(path: Path) -> tuple[int, int, int]:
    """(size, mtime_ns, inode): a file that looks the same on two polls is no longer being written."""
    st = path.stat()
    return st.st_size, st.st_mtime_ns, st.st_ino
