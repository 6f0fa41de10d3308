"""Episode runner shared by fp-eval (local checkpoint) and sim_worker (remote server).

A policy is any object with
    reset()                                   new episode: forget the observation history
    act(points (N, 3), agent_pos (Ds,)) -> (k, Da) actions to execute in order
and optionally
    observe(points, agent_pos)                push a frame into the history without inference
    observe_every_frame: bool                 observe every frame between calls, not only the history's
    n_obs_steps: int                          frames of history the policy conditions on
    end_episode(success: bool)                the episode is over, with its outcome (called after each one)
    describe() -> dict                        what it is (goes into the summary)

Control loop per episode: reset the env to the layout of (seed, episode) on the chosen stream,
observe, call the policy, execute its chunk, repeat until max_steps (or the first success when
``stop_on_success``). Success is the task's success flag at any step. When the policy has
``observe``, the frames of the n_obs_steps - 1 steps before each call are pushed too, so the history
holds consecutive frames, as in training windows ("consecutive"); otherwise the history is built from
the frames of successive calls ("per-call"). A policy with ``observe_every_frame`` (a served one: the
server may record the episode, and labels each frame with the action executed at it) is given every
frame between two calls, one observation per step.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from flowpolicy.sim_worker.envs import make_env
from flowpolicy.sim_worker.observation import ObsConfig, ObservationPipeline
from flowpolicy.sim_worker.seeding import layout_seed
from flowpolicy.sim_worker.tasks import Task, resolve_task
from flowpolicy.sim_worker.trace import Trace, check_path


class PolicyOutputError(RuntimeError):
    """The policy returned something that cannot be executed; str() is one line."""


@dataclass
class EpisodeResult:
    seed: int
    episode: int
    layout_seed: int
    success: bool
    length: int                       # env steps executed
    first_success_step: int | None    # 1-based step at which success was first seen
    policy_calls: int


def percentiles(values_ms: list[float]) -> dict:
    if not values_ms:
        return {"p50": None, "p90": None, "p99": None, "mean": None, "max": None, "n": 0}
    a = np.asarray(values_ms, dtype=np.float64)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": round(float(p50), 4), "p90": round(float(p90), 4), "p99": round(float(p99), 4),
            "mean": round(float(a.mean()), 4), "max": round(float(a.max()), 4), "n": int(a.size)}


class EpisodeRunner:
    """Owns one env and its observation pipeline; ``close()`` releases the renderer."""

    def __init__(self, task: str | Task, obs: ObsConfig | None = None, *, max_steps: int | None = None,
                 stop_on_success: bool = True):
        self.task = resolve_task(task) if isinstance(task, str) else task
        self.max_steps = max_steps or self.task.family.max_steps
        self.env = make_env(self.task, max_steps=self.max_steps)
        self.obs_config = obs or ObsConfig.for_task(self.task)
        self.pipeline = ObservationPipeline(self.env, self.obs_config)
        self.stop_on_success = stop_on_success
        self.latency_ms: list[float] = []   # one per policy call (act)
        self.obs_ms: list[float] = []       # one per observation computed
        self.steps = 0
        self.wall_s = 0.0

    def _observe(self):
        t0 = time.perf_counter()
        o = self.pipeline.observe()
        self.obs_ms.append((time.perf_counter() - t0) * 1e3)
        return o

    def _check(self, actions) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float32)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != self.env.action_dim:
            raise PolicyOutputError(f"policy returned actions of shape {a.shape}, expected (k, {self.env.action_dim})")
        if not np.isfinite(a).all():
            raise PolicyOutputError("policy returned non-finite actions")
        return a

    def run_episode(self, policy, seed: int, episode: int, *, layouts: str = "eval", recorder=None,
                    trace=None) -> EpisodeResult:
        ls = layout_seed(seed, episode, layouts)
        t_start = time.perf_counter()
        self.env.reset(ls)
        policy.reset()
        n_obs = int(getattr(policy, "n_obs_steps", 1))
        observes = hasattr(policy, "observe")
        pushes = n_obs - 1 if observes else 0
        every = observes and bool(getattr(policy, "observe_every_frame", False))
        t, calls, first = 0, 0, None
        obs = self._observe()
        last_points = obs.points
        if recorder is not None:
            recorder.frame(self.pipeline, last_points)
        while t < self.max_steps:
            t0 = time.perf_counter()
            actions = policy.act(obs.points, obs.agent_pos)
            self.latency_ms.append((time.perf_counter() - t0) * 1e3)
            calls += 1
            actions = self._check(actions)
            k = len(actions)
            done = False
            for j, a in enumerate(actions):
                before = self.env.full_state() if trace is not None else None
                r = self.env.step(a)
                if trace is not None:
                    trace.step(before, r.action)
                t += 1
                if r.success and first is None:
                    first = t
                done = t >= self.max_steps or (first is not None and self.stop_on_success)
                if not done and j == k - 1:
                    obs = self._observe()                  # the frame the next call acts on
                    last_points = obs.points
                elif not done and (every or j >= k - 1 - pushes):
                    o = self._observe()                    # one of the n_obs_steps - 1 frames before it (or any)
                    policy.observe(o.points, o.agent_pos)
                    last_points = o.points
                if recorder is not None:
                    recorder.frame(self.pipeline, last_points)
                if done:
                    break
            if done:
                break
        end_episode = getattr(policy, "end_episode", None)
        if callable(end_episode):
            end_episode(first is not None)
        self.steps += t
        self.wall_s += time.perf_counter() - t_start
        if trace is not None:
            trace.end_episode(seed, episode, ls, first is not None)
        return EpisodeResult(seed, episode, ls, first is not None, t, first, calls)

    def close(self) -> None:
        self.pipeline.close()
        self.env.close()


def run_episodes(task: str | Task, policy, *, seeds: list[int], episodes: int, obs: ObsConfig | None = None,
                 layouts: str = "eval", max_steps: int | None = None, stop_on_success: bool = True,
                 record: str | None = None, record_episodes: int = 1, record_failures: bool = False,
                 progress: bool = False, episode_ids: list[tuple[int, int]] | None = None, raw: bool = False,
                 trace: str | None = None) -> dict:
    """Run ``episodes`` episodes per seed (or exactly ``episode_ids`` [(seed, i), ...]); JSON-ready summary.
    With ``record``, the video holds the first ``record_episodes`` episodes, or with ``record_failures`` the
    first that many failed ones (each episode is recorded and dropped if it succeeds). With ``trace`` (.npz),
    every step's simulator state and action is written there (flowpolicy.sim_worker.trace)."""
    ids = episode_ids if episode_ids is not None else [(s, i) for s in seeds for i in range(episodes)]
    if trace is not None:
        check_path(trace)
    tracer = Trace() if trace is not None else None
    runner = EpisodeRunner(task, obs, max_steps=max_steps, stop_on_success=stop_on_success)
    recorder = None
    if record:
        from flowpolicy.sim_worker.video import Recorder
        try:
            recorder = Recorder(record, runner.obs_config)
        except ValueError:
            runner.close()
            raise
    results: list[EpisodeResult] = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(ids), desc=f"{runner.task.name} eval", unit="ep", dynamic_ncols=True)
    recorded: list[tuple[int, int]] = []
    try:
        for s, i in ids:
            rec = recorder if recorder is not None and len(recorded) < record_episodes else None
            mark = rec.mark() if rec is not None else 0
            results.append(runner.run_episode(policy, s, i, layouts=layouts, recorder=rec, trace=tracer))
            if rec is not None:
                if record_failures and results[-1].success:
                    rec.drop_from(mark)
                else:
                    recorded.append((s, i))
            if bar:
                bar.update(1)
                bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
    finally:
        if bar:
            bar.close()
        if recorder is not None:
            recorder.close()
        runner.close()
    if tracer is not None:
        tracer.save(trace)
    return summarize(runner, results, policy, seeds=sorted({s for s, _ in ids}), layouts=layouts,
                     record=record if recorded else None, raw=raw) | (
        {"recorded_episodes": [{"seed": s, "episode": i} for s, i in recorded]} if record else {}) | (
        {"trace": str(trace)} if trace is not None else {})


def summarize(runner: EpisodeRunner, results: list[EpisodeResult], policy, *, seeds, layouts, record,
              raw: bool = False) -> dict:
    """The JSON summary; ``raw`` adds the per-call latencies (to merge the summaries of several workers)."""
    n = len(results)
    per_seed = {}
    for s in seeds:
        rs = [r for r in results if r.seed == s]
        per_seed[str(s)] = (sum(r.success for r in rs) / len(rs)) if rs else None
    describe = getattr(policy, "describe", None)
    return {
        "task": runner.task.name,
        "env_id": runner.task.env_id,
        "seeds": list(seeds),
        "layout_stream": layouts,
        "success_rate": (sum(r.success for r in results) / n) if n else 0.0,
        "n_episodes": n,
        "per_seed_success_rate": per_seed,
        "episodes": [asdict(r) for r in results],
        "latency_ms": percentiles(runner.latency_ms),
        "obs_ms": percentiles(runner.obs_ms),
        "steps": runner.steps,
        "steps_per_s": round(runner.steps / runner.wall_s, 2) if runner.wall_s > 0 else None,
        "wall_s": round(runner.wall_s, 3),
        "max_steps": runner.max_steps,
        "stop_on_success": runner.stop_on_success,
        "history": "consecutive" if hasattr(policy, "observe") else "per-call",
        "observation": runner.obs_config.to_dict(),
        "policy": describe() if callable(describe) else {"kind": type(policy).__name__},
        "record": record,
    } | ({"raw": {"latency_ms": runner.latency_ms, "obs_ms": runner.obs_ms}} if raw else {})
