"""fp-bench backends: the CPU inference backends side by side on the same weights and inputs.

    eager     the network as trained (plain fp32 PyTorch)
    folded    convolutions reduced to their live taps at the horizon (policy/fold.py)
    onnx      the folded policy in ONNX Runtime (policy/onnx_backend.py): fp-serve's default on the CPU
    compiled  the folded policy under torch.compile (inductor; optional: a C++ compiler and a long wait)

For batch 1 and 32: median ms per call (interleaved runs), the ratio to eager, the largest action
difference from eager, and the start-up cost (export / compile seconds) each backend pays once.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from flowpolicy.policy.fold import fold_policy
from flowpolicy.policy.onnx_backend import OnnxPolicy

from .nfe import example_inputs, make_policies
from .timing import interleaved, median_ms


def _torch_call(fn, inputs):
    def call():
        with torch.inference_mode():
            return fn(inputs[0], inputs[1], noise=inputs[2]).numpy()
    return call


def run(preset: str = "paper", n_points: int = 512, batches: tuple[int, ...] = (1, 32), runs: int = 20,
        compile: bool = True) -> dict:
    plain = make_policies(preset, n_points, "cpu")["flowpolicy"]
    t0 = time.perf_counter()
    folded = fold_policy(plain)
    startup = {"eager": 0.0, "folded": time.perf_counter() - t0}
    t0 = time.perf_counter()
    onnx = OnnxPolicy.build(folded)
    startup["onnx"] = startup["folded"] + time.perf_counter() - t0
    compiled = None
    if compile:
        compiled = torch.compile(folded.predict_action, dynamic=False)
    out: dict = {"preset": preset, "n_points": n_points, "threads": torch.get_num_threads(), "runs": runs,
                 "startup_s": startup, "batches": {}}
    for b in batches:
        inputs = example_inputs(plain, b, "cpu")
        fns = {"eager": _torch_call(plain.predict_action, inputs), "folded": _torch_call(folded.predict_action, inputs),
               "onnx": _torch_call(onnx.predict_action, inputs)}
        if compiled is not None:
            fns["compiled"] = _torch_call(compiled, inputs)
            t0 = time.perf_counter()
            fns["compiled"]()  # the first call compiles for this batch size
            startup[f"compiled_b{b}"] = startup["folded"] + time.perf_counter() - t0
        n = runs if b == 1 else max(3, runs // 4)
        times = interleaved(fns, n, warmup=2)
        ref = fns["eager"]()
        row = {}
        for name, fn in fns.items():
            ms = median_ms(times[name])
            row[name] = {"ms": ms, "speedup_vs_eager": median_ms(times["eager"]) / ms,
                         "max_abs_diff": float(np.abs(fn() - ref).max())}
        out["batches"][str(b)] = row
    ms_b1 = {k: v["ms"] for k, v in out["batches"][str(batches[0])].items()}
    out["fastest_b1"] = min(ms_b1, key=ms_b1.get)
    return out
