"""fp-bench nfe: batch-1 latency of one-step FlowPolicy vs the DDIM-10 baseline on the same network and
inputs (encoder and normalization included), and of the plain network vs the optimised one that fp-serve
serves by default (on the CPU: the folded network in ONNX Runtime; the folded torch network beside it)."""
from __future__ import annotations

import torch

from flowpolicy.policy.config import make_config
from flowpolicy.policy.fold import fold_policy
from flowpolicy.policy.onnx_backend import OnnxPolicy
from flowpolicy.policy.policy import Policy

from .timing import interleaved, median_ms, percentiles_ms


def make_policies(preset: str, n_points: int, device: str, seed: int = 0) -> dict[str, Policy]:
    """The same random weights under both heads: only the sampler differs."""
    torch.manual_seed(seed)
    flow = Policy(make_config(preset, n_points=n_points, state_dim=9, action_dim=4)).eval().to(device)
    ddim = Policy(make_config(preset, n_points=n_points, state_dim=9, action_dim=4, method="ddim")).eval().to(device)
    ddim.load_state_dict(flow.state_dict())
    return {"flowpolicy": flow, "ddim10": ddim}


def example_inputs(policy: Policy, batch: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s = policy.spec
    points = torch.rand(batch, s.n_obs_steps, s.n_points, 3, generator=g).to(device)
    agent_pos = torch.rand(batch, s.n_obs_steps, s.state_dim, generator=g).to(device)
    noise = torch.randn(batch, s.horizon, s.action_dim, generator=g).to(device)
    return points, agent_pos, noise


def run(preset: str = "paper", n_points: int = 512, runs: int = 30, device: str = "cpu") -> dict:
    pol = make_policies(preset, n_points, device)
    folded = fold_policy(pol["flowpolicy"])
    folded_ddim = fold_policy(pol["ddim10"])
    points, agent_pos, noise = example_inputs(pol["flowpolicy"], 1, device)

    def call(p):
        def f():
            with torch.inference_mode():
                out = p.predict_action(points, agent_pos, noise=noise)
            if device == "cuda":
                torch.cuda.synchronize()
            return out
        return f

    fns = {"flowpolicy": call(pol["flowpolicy"]), "folded": call(folded), "ddim10": call(pol["ddim10"]),
           "ddim10_folded": call(folded_ddim)}
    if device == "cpu":  # "optimized" is what fp-serve serves by default: the folded net in ONNX Runtime on CPU
        fns["optimized"] = call(OnnxPolicy.build(folded))
    else:
        fns["optimized"] = fns["folded"]
    times = interleaved(fns, runs)
    with torch.inference_mode():
        ref = fns["flowpolicy"]()
        diff = (ref - fns["optimized"]()).abs().max().item()
        folded_diff = (ref - fns["folded"]()).abs().max().item()
    flow_ms, ddim_ms, opt_ms = (median_ms(times[k]) for k in ("flowpolicy", "ddim10", "optimized"))
    return {
        "preset": preset, "device": device, "batch": 1, "n_points": n_points, "runs": runs,
        "threads": torch.get_num_threads(),
        "params_m": round(sum(p.numel() for p in pol["flowpolicy"].parameters()) / 1e6, 2),
        "flowpolicy_ms": flow_ms, "ddim10_ms": ddim_ms, "speedup": ddim_ms / flow_ms,
        "plain_ms": flow_ms, "optimized_ms": opt_ms, "speedup_vs_plain_b1": flow_ms / opt_ms,
        "optimized_backend": "onnx" if device == "cpu" else "folded",
        "folded_ms": median_ms(times["folded"]), "speedup_folded_vs_plain_b1": flow_ms / median_ms(times["folded"]),
        "folded_max_abs_diff": folded_diff,
        "ddim10_folded_ms": median_ms(times["ddim10_folded"]),
        "max_abs_diff": diff,
        "latency_ms": {k: percentiles_ms(v) for k, v in times.items()},
    }
