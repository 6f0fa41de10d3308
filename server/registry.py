"""Loaded model versions: which one a new episode gets, and when an old one is freed.

A model name has one or more loaded versions (a version is the checkpoint file's content hash). New
episodes get the name's `current` version: the pinned one if an operator pinned one, else the newest
one added and not withdrawn. An episode holds its version (`acquire` / `release`) until it ends, so
the answers of one episode never mix versions. A version that is neither current, nor the newest, nor
held is retired at once: its batcher stops and the model is dropped, so memory stays bounded however
many swaps there were. A withdrawn version (its file removed, or unloaded by RPC) serves the episodes that hold
it and is retired after the last one.

Everything here runs on the server's event loop thread.
"""

from __future__ import annotations

import gc
import itertools
import logging
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace

from flowpolicy.policy.allocator import release_freed_memory
from flowpolicy.server.batcher import DynamicBatcher
from flowpolicy.server.errors import NotFound, clip
from flowpolicy.server.models import ServedModel
from flowpolicy.v1.spec import ModelSpec

log = logging.getLogger(__name__)

MODEL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")  # no '@': NAME@VERSION pins a version

# What a client sees of a model's shapes: a new version of a name must keep them (running clients
# built their pipelines for them); a model with other shapes is served under another name.
SHAPE_FIELDS = ("n_points", "state_dim", "action_dim", "n_obs_steps", "executed_steps")


class SpecChanged(ValueError):
    """A new version whose observation/action shapes differ from the loaded ones; str() is one line."""


@dataclass(eq=False)
class Version:
    model: ServedModel
    batcher: DynamicBatcher
    order: int
    holders: int = 0         # episodes running on it
    withdrawn: bool = False  # no new episodes (file removed / unloaded)

    @property
    def name(self) -> str:
        return self.model.name

    @property
    def version(self) -> str:
        return self.model.description.version


class Registry:
    def __init__(self, make_batcher: Callable[[ServedModel], DynamicBatcher],
                 on_change: Callable[[str], None] = lambda name: None,
                 on_retire: Callable[[Version], None] = lambda v: None):
        self._make_batcher = make_batcher
        self._on_change, self._on_retire = on_change, on_retire
        self._by_name: dict[str, dict[str, Version]] = {}
        self._pinned: dict[str, str] = {}
        self._order = itertools.count()
        self.started = False
        self.trim = True  # hand an unloaded version's memory back to the kernel (docs/serving.md)
        self.specs: dict[str, object] = {}  # name -> PolicySpec that requests are decoded against

    # ---- loading -----------------------------------------------------------------------------
    def add(self, model: ServedModel) -> tuple[Version, bool]:
        """A loaded, warmed-up model -> (its Version, whether it was new); an already loaded version
        of the same content is reused (rollback to a version some episode still holds)."""
        name, version = model.name, model.description.version
        versions = self._by_name.setdefault(name, {})
        if version in versions:
            v = versions[version]
            v.withdrawn, v.order = False, next(self._order)
            self._changed(name)
            return v, False
        for other in versions.values():
            diff = [f for f in SHAPE_FIELDS
                    if getattr(other.model.description, f) != getattr(model.description, f)]
            if diff:
                raise SpecChanged(f"model {name}: version {version} changes {', '.join(diff)} of the served "
                                  f"version {other.version}; serve it under another name")
        v = Version(model, self._make_batcher(model), next(self._order))
        if self.started:
            v.batcher.start()
        versions[version] = v
        self._changed(name)
        return v, True

    def withdraw(self, name: str, version: str | None = None) -> list[str]:
        """No new episodes for these versions (all of `name`'s when version is None) -> their ids."""
        found = [v for v in self._by_name.get(name, {}).values()
                 if (version is None or v.version == version) and not v.withdrawn]
        if not found:
            what = f"model {clip(name)!r}" + (f" version {clip(version)!r}" if version else "")
            raise NotFound(f"{what} is not loaded")
        for v in found:
            v.withdrawn = True
        if self._pinned.get(name) in {v.version for v in found}:
            del self._pinned[name]
        self._changed(name)
        return [v.version for v in found]

    def pin(self, name: str, version: str | None) -> ModelSpec:
        """New episodes of `name` get `version` (None: the newest again) -> the current spec."""
        if version:
            self.get(name, version)
            self._pinned[name] = version
        else:
            self._pinned.pop(name, None)
        self._changed(name)
        return self.describe(self.current(name))

    # ---- episodes ----------------------------------------------------------------------------
    def current(self, name: str) -> Version:
        versions = self._by_name.get(name, {})
        pinned = self._pinned.get(name)
        if pinned in versions:
            return versions[pinned]
        live = [v for v in versions.values() if not v.withdrawn]
        if not live:
            served = ", ".join(sorted(self.names())) or "none"
            raise NotFound(f"model: no model named {clip(name)!r}; served: {served}")
        return max(live, key=lambda v: v.order)

    def get(self, name: str, version: str) -> Version:
        v = self._by_name.get(name, {}).get(version)
        if v is None or v.withdrawn:
            loaded = ", ".join(sorted(x.version for x in self._by_name.get(name, {}).values() if not x.withdrawn))
            raise NotFound(f"model {clip(name)!r} has no loaded version {clip(version)!r}; loaded: {loaded or 'none'}")
        return v

    def choose(self, name: str, version: str | None) -> Version:
        """The version a new episode of `name` gets: `version` if the request pins one, else current."""
        return self.get(name, version) if version else self.current(name)

    def acquire(self, v: Version) -> None:
        v.holders += 1

    def release(self, v: Version) -> None:
        v.holders -= 1
        self._retire_unused(v.name)

    # ---- what is served ----------------------------------------------------------------------
    def names(self) -> list[str]:
        """Names that new episodes can get."""
        return [n for n, vs in self._by_name.items() if any(not v.withdrawn for v in vs.values())]

    def versions(self) -> list[Version]:
        return [v for vs in self._by_name.values() for v in sorted(vs.values(), key=lambda v: v.order)]

    def describe(self, v: Version) -> ModelSpec:
        try:
            current = self.current(v.name) is v
        except NotFound:
            current = False
        return replace(v.model.description, current=current, pinned=self._pinned.get(v.name) == v.version)

    def start(self) -> None:
        self.started = True
        for v in self.versions():
            v.batcher.start()

    def stop(self, timeout: float | None) -> None:
        for v in self.versions():
            v.batcher.stop(drain=False, timeout=timeout)

    # ---- internals ---------------------------------------------------------------------------
    def _changed(self, name: str) -> None:
        self._retire_unused(name)
        versions = self._by_name.get(name, {})
        if versions:  # decoded against the current spec, or a draining one's (the shapes are equal)
            try:
                self.specs[name] = self.current(name).model.spec
            except NotFound:
                self.specs[name] = next(iter(versions.values())).model.spec
        else:
            self.specs.pop(name, None)
            self._by_name.pop(name, None)
        self._on_change(name)

    def _retire_unused(self, name: str) -> None:
        """Unload what nobody can get any more: a version that is neither current, nor the newest (kept
        for an unpin), nor held by an episode."""
        versions = self._by_name.get(name, {})
        live = [v for v in versions.values() if not v.withdrawn]
        keep = {id(max(live, key=lambda v: v.order))} if live else set()
        try:
            keep.add(id(self.current(name)))
        except NotFound:
            pass
        for key, v in list(versions.items()):
            if id(v) not in keep and v.holders == 0:
                del versions[key]
                log.info("model %s: version %s unloaded", name, v.version)
                self._on_retire(v)
                # stop() joins the worker thread: off the event loop
                threading.Thread(target=_unload, args=(v.batcher, self.trim), daemon=True,
                                 name=f"retire-{name}").start()
        if not versions and name in self._by_name:
            del self._by_name[name]
            self.specs.pop(name, None)


def _unload(batcher: DynamicBatcher, trim: bool) -> None:
    """Stop a retired version's batcher (its thread holds the model's last reference), then return the
    freed memory to the kernel."""
    batcher.stop(timeout=30)
    del batcher
    gc.collect()
    if trim:
        release_freed_memory()
