"""Expert demonstrations -> DP3-layout zarr dataset, through the one observation pipeline.

Each episode: reset to the layout of (seed, episode index) on the "demo" stream, then for every step
record (points, state, full_state [, depth, rgb]) of the current frame and the action the scripted
expert chose, clipped to [-1, 1] (what the env executes: the experts emit values outside the box).
An episode is kept only if its success flag was on for at least ``min_success_steps`` steps (5, as
the reference). Every kept episode is on disk when the next one starts, so an interrupt leaves a
valid dataset of the finished episodes.
"""

from __future__ import annotations

import datetime
import importlib.metadata as md
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flowpolicy.sim_worker.envs import make_env
from flowpolicy.sim_worker.observation import ObsConfig, ObservationPipeline
from flowpolicy.sim_worker.seeding import LAYOUTS, layout_seed
from flowpolicy.sim_worker.tasks import resolve_task


def package_versions() -> dict[str, str]:
    out = {}
    for name in ("flowpolicy-serving", "mujoco", "metaworld", "gymnasium", "gymnasium-robotics", "numpy",
                 "fpsample", "zarr"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


@dataclass
class Episode:
    index: int          # episode index on the demo stream (layout = f(seed, index))
    layout_seed: int
    length: int
    success_steps: int
    first_success: int | None
    arrays: dict = field(repr=False, default_factory=dict)  # point_cloud (T,N,3), state, action, ...


def run_expert_episode(env, pipeline: ObservationPipeline, seed: int, index: int, max_steps: int, *,
                       keep_depth: bool = False, rgb_size: int | None = None, record: bool = True) -> Episode:
    """One scripted-expert episode of max_steps steps; arrays filled when ``record``."""
    ls = layout_seed(seed, index, "demo")
    env.reset(ls)
    frames: dict[str, list] = {k: [] for k in ("point_cloud", "state", "action", "full_state", "depth", "img")}
    success_steps, first = 0, None
    for t in range(max_steps):
        if record:
            obs = pipeline.observe(keep_depth=keep_depth)
            frames["point_cloud"].append(obs.points)
            frames["state"].append(obs.agent_pos)
            frames["full_state"].append(env.full_state())
            if keep_depth:
                frames["depth"].append(obs.depth)
            if rgb_size:
                frames["img"].append(pipeline.rgb(rgb_size))
        result = env.step(env.expert_action())
        if record:
            frames["action"].append(result.action)
        if result.success:
            success_steps += 1
            first = t if first is None else first
    arrays = {k: np.stack(v) for k, v in frames.items() if v}
    return Episode(index, ls, max_steps, success_steps, first, arrays)


@dataclass
class CollectResult:
    kept: int
    tried: int
    mean_length: float
    interrupted: bool
    out: str


def collect(task: str, episodes: int, out: str | Path, *, seed: int = 0, obs: ObsConfig | None = None,
            max_steps: int | None = None, max_tries: int | None = None, min_success_steps: int = 5,
            depth: bool = False, rgb: bool = False, progress: bool = True) -> CollectResult:
    """Collect until ``episodes`` demos are kept (or ``max_tries`` episodes ran, default 3x)."""
    from flowpolicy.policy.dataset import DatasetWriter

    t = resolve_task(task)
    env = make_env(t, max_steps=max_steps)
    if not env.has_expert:
        env.close()
        raise ValueError(f"no scripted expert for {t.name}: import a DP3-format dataset instead (fp-collect --import-dp3)")
    cfg = obs or ObsConfig.for_task(t)
    steps = max_steps or t.family.max_steps
    tries_cap = max_tries or 3 * episodes
    attrs = {
        "task": t.name, "env_id": t.env_id, "env_kind": t.kind,
        "observation": cfg.to_dict(),
        "camera": cfg.camera, "image_size": cfg.image_size, "crop": list(cfg.crop), "n_points": cfg.n_points,
        "seed": seed, "source": "scripted expert (metaworld.policies)",
        "action": "executed action: the expert's output clipped to [-1, 1]",
        "state": "hand xyz + rightEndEffector xyz + leftEndEffector xyz (9)",
        "state_xyz": [list(t) for t in env.state_xyz],
        "max_steps": steps, "min_success_steps": min_success_steps,
        "layouts": {"stream": "demo", "stream_id": LAYOUTS["demo"],
                    "rule": "layout_seed = SeedSequence([stream_id, seed, index]).generate_state(1)[0] >> 1"},
        "versions": package_versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    writer = DatasetWriter(out, attrs)
    pipeline = ObservationPipeline(env, cfg)
    kept: list[Episode] = []
    tried = 0
    interrupted = False
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=episodes, desc=f"{t.name} demos", unit="ep", dynamic_ncols=True)
    try:
        while len(kept) < episodes and tried < tries_cap:
            ep = run_expert_episode(env, pipeline, seed, tried, steps, keep_depth=depth,
                                    rgb_size=cfg.image_size if rgb else None)
            tried += 1
            if ep.success_steps >= min_success_steps:
                a = ep.arrays
                writer.add_episode(a["point_cloud"], a["state"], a["action"], depth=a.get("depth"),
                                   img=a.get("img"), full_state=a.get("full_state"))
                ep.arrays = {}
                kept.append(ep)
                if bar:
                    bar.update(1)
            if bar:
                bar.set_postfix(kept=f"{len(kept)}/{tried}")
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar:
            bar.close()
        writer.close()
        pipeline.close()
        env.close()
        _record_layouts(out, kept, tried)
    mean_len = float(np.mean([e.length for e in kept])) if kept else 0.0
    return CollectResult(len(kept), tried, mean_len, interrupted, str(out))


def _record_layouts(out, kept: list[Episode], tried: int) -> None:
    """Which layouts the demos used (episode indices and seeds), so evaluation can stay off them."""
    import zarr

    root = zarr.open_group(str(out), mode="r+")
    layouts = dict(root.attrs.get("layouts", {}))
    layouts.update({"episodes_tried": tried, "kept_indices": [e.index for e in kept],
                    "kept_layout_seeds": [e.layout_seed for e in kept],
                    "first_success_steps": [e.first_success for e in kept]})
    root.attrs["layouts"] = layouts
