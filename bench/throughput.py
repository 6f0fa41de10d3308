"""fp-bench throughput: served actions/s against concurrent streams with batching on and off (the
run of flowpolicy.bench.serving, servers in their own processes), next to the bare batched forward
pass at the batch size the server realised, and the plain vs optimized forward at batch 32."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch

from flowpolicy.policy.fold import fold_policy
from flowpolicy.policy.onnx_backend import OnnxPolicy
from flowpolicy.policy.random_checkpoint import make_random_checkpoint
from flowpolicy.server.models import Payload, ServedModel

from . import serving
from .nfe import example_inputs, make_policies
from .timing import interleaved, median_ms, torch_threads


def bare_forward(model: ServedModel, batch: int, runs: int = 10) -> float:
    """Actions per second of ServedModel.run_batch at `batch` (the server's own forward, no transport)."""
    s = model.spec
    rng = np.random.default_rng(0)
    payloads = [Payload(rng.uniform(-1, 1, (s.n_obs_steps, s.n_points, 3)).astype(np.float32),
                        rng.uniform(0, 1, (s.n_obs_steps, s.state_dim)).astype(np.float32), None) for _ in range(batch)]
    t = interleaved({"f": lambda: model.run_batch(payloads)}, runs, warmup=2)["f"]
    return batch * s.executed_steps / (median_ms(t) / 1000)


def plain_vs_folded_b32(preset: str, n_points: int, runs: int = 5) -> dict:
    pol = make_policies(preset, n_points, "cpu")["flowpolicy"]
    folded = fold_policy(pol)
    points, agent_pos, noise = example_inputs(pol, 32, "cpu")

    def call(p):
        def f():
            with torch.inference_mode():
                return p.predict_action(points, agent_pos, noise=noise)
        return f
    served = call(OnnxPolicy.build(folded))  # the served default on the CPU
    t = interleaved({"plain": call(pol), "folded": call(folded), "optimized": served}, runs, warmup=1)
    plain, opt = median_ms(t["plain"]), median_ms(t["optimized"])
    with torch.inference_mode():
        diff = (call(pol)() - served()).abs().max().item()
    return {"plain_b32_ms": plain, "optimized_b32_ms": opt, "speedup_vs_plain_b32": plain / opt, "max_abs_diff_b32": diff,
            "folded_b32_ms": median_ms(t["folded"]), "optimized_backend": "onnx"}


def run(preset: str = "paper", n_points: int = 512, threads: int = 2, streams=(1, 8, 32, 64),
        duration_s: float = 6.0, rounds: int = 2, plot: str | None = None, server_args: tuple[str, ...] = ()) -> dict:
    """server_args: more fp-serve flags for its servers (batching on and off), e.g. ("--gil-switch-ms", "5")."""
    with torch_threads(threads):
        r = serving.run(preset, n_points, threads, rounds, duration_s, list(streams), rounds, server_args=server_args)
        with tempfile.TemporaryDirectory() as tmp:
            model = ServedModel.load(make_random_checkpoint(Path(tmp) / "b.pt", preset, n_points), name="b",
                                     device="cpu", max_batch_size=max(streams))
        bare = {}
        for on in r["throughput"]["batching_on"]:
            b = max(1, int(round(on["mean_batch_size"])))
            bare[b] = bare.get(b) or bare_forward(model, b)
        b32 = plain_vs_folded_b32(preset, n_points)
    executed = model.spec.executed_steps
    points = []
    for on, off in zip(r["throughput"]["batching_on"], r["throughput"]["batching_off"]):
        b = max(1, int(round(on["mean_batch_size"])))
        points.append({
            "streams": on["streams"],
            "served_actions_per_s_on": on["requests_per_s"] * executed,
            "served_actions_per_s_off": off["requests_per_s"] * executed,
            "mean_batch_size": on["mean_batch_size"], "p50_ms_on": on.get("p50_ms"), "p99_ms_on": on.get("p99_ms"),
            "p50_ms_off": off.get("p50_ms"), "p99_ms_off": off.get("p99_ms"),
            "bare_batch": b, "bare_actions_per_s": bare[b],
            # Where efficiency goes: the batcher's share of the wall time in passes, and its mean pass
            # against the bare pass at the realised batch (slower when it shares the cores).
            "worker_busy_on": on.get("worker_busy"), "server_pass_ms_on": on.get("server_pass_ms"),
            "bare_pass_ms": b * executed / bare[b] * 1e3,
        })
    out = {"preset": preset, "n_points": n_points, "torch_threads": threads, "server_args": list(server_args),
           "points": points,
           "load_average": r["load_average"], **b32}
    at = {p["streams"]: p for p in points}
    ref = at.get(32) or points[-1]
    out["efficiency"] = ref["served_actions_per_s_on"] / ref["bare_actions_per_s"]
    out["batching_gain"] = ref["served_actions_per_s_on"] / ref["served_actions_per_s_off"]
    out["reference_streams"] = ref["streams"]
    if plot:
        _plot(points, plot, preset)
        out["plot"] = plot
    return out


def _plot(points: list[dict], path: str, preset: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = [p["streams"] for p in points]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    a1.plot(s, [p["served_actions_per_s_on"] for p in points], "o-", label="batching on")
    a1.plot(s, [p["served_actions_per_s_off"] for p in points], "s--", label="batching off")
    a1.plot(s, [p["bare_actions_per_s"] for p in points], "k:", label="bare forward at realised batch")
    a1.set(xlabel="concurrent streams", ylabel="actions / s", title=f"throughput ({preset})", xscale="log")
    a2.plot(s, [p["p50_ms_on"] for p in points], "o-", label="p50 on")
    a2.plot(s, [p["p99_ms_on"] for p in points], "o:", label="p99 on")
    a2.plot(s, [p["p50_ms_off"] for p in points], "s--", label="p50 off")
    a2.set(xlabel="concurrent streams", ylabel="Act latency (ms)", title="latency", xscale="log", yscale="log")
    for a in (a1, a2):
        a.set_xticks(s, [str(x) for x in s])
        a.minorticks_off()
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
