"""fp-bench gpu: the paper-size network on CUDA: eager vs folded vs folded + CUDA graph, fp32 vs bf16,
batch 1 and 32, one-step vs DDIM-10. Prepared to run in one short call on a GPU machine (bench/gpu.sh)."""
from __future__ import annotations

import torch

from flowpolicy.policy.cuda_graph import GraphedPolicy
from flowpolicy.policy.fold import fold_policy

from .nfe import example_inputs, make_policies
from .timing import interleaved, median_ms, percentiles_ms


def _eager(policy, inputs):
    points, agent_pos, noise = inputs

    def f():
        with torch.inference_mode():
            out = policy.predict_action(points, agent_pos, noise=noise)
        torch.cuda.synchronize()
        return out
    return f


def _graphed(graphed, inputs):
    def f():
        out = graphed(*inputs)
        torch.cuda.synchronize()
        return out
    return f


def run(preset: str = "paper", n_points: int = 512, runs: int = 100, batches=(1, 32)) -> dict:
    if not torch.cuda.is_available():
        raise RuntimeError("fp-bench gpu needs a CUDA device")
    torch.backends.cudnn.benchmark = True
    pol = make_policies(preset, n_points, "cuda")
    plain, ddim = pol["flowpolicy"], pol["ddim10"]
    folded = fold_policy(plain)
    folded_bf16 = fold_policy(plain).to(torch.bfloat16)
    result: dict = {"preset": preset, "device": torch.cuda.get_device_name(0), "n_points": n_points, "runs": runs}
    for b in batches:
        inputs = example_inputs(plain, b, "cuda")
        inputs_bf16 = tuple(x.to(torch.bfloat16) for x in inputs)
        fns = {
            "plain": _eager(plain, inputs),
            "folded": _eager(folded, inputs),
            "folded_graph": _graphed(GraphedPolicy(folded, b), inputs),
            "folded_graph_bf16": _graphed(GraphedPolicy(folded_bf16, b, torch.bfloat16), inputs_bf16),
            "ddim10": _eager(ddim, inputs),
        }
        times = interleaved(fns, runs if b == 1 else max(10, runs // 4), warmup=5)
        ref = fns["plain"]().float()
        diffs = {k: (fns[k]().float() - ref).abs().max().item() for k in ("folded", "folded_graph", "folded_graph_bf16")}
        ms = {k: median_ms(v) for k, v in times.items()}
        result[f"b{b}"] = {
            "ms": ms, "latency_ms": {k: percentiles_ms(v) for k, v in times.items()}, "max_abs_diff": diffs,
            "speedup_vs_plain": {k: ms["plain"] / ms[k] for k in ms},
            "ddim10_over_flowpolicy": ms["ddim10"] / ms["plain"],
            "actions_per_s_best": b * plain.spec.executed_steps / (min(ms.values()) / 1000),
        }
    b1 = result["b1"]["ms"]
    result.update({"flowpolicy_ms": b1["plain"], "ddim10_ms": b1["ddim10"], "speedup": b1["ddim10"] / b1["plain"],
                   "optimized_ms": b1["folded_graph"], "optimized_bf16_ms": b1["folded_graph_bf16"]})
    return result
