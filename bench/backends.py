"""fp-bench backends: the CPU inference backends side by side on the same weights and inputs.

    eager       the network as trained (plain fp32 PyTorch)
    folded      convolutions reduced to their live taps at the horizon (policy/fold.py)
    onnx        the folded policy in ONNX Runtime (policy/onnx_backend.py): fp-serve's default on the CPU
    bf16, int8  the folded policy in OpenVINO at low precision (policy/openvino_backend.py): fp-serve --backend
    compiled    the folded policy under torch.compile (inductor; optional: a C++ compiler and a long wait)
and, with --candidates, the low-precision designs that were measured and not kept (docs/serving.md, "Low
precision"): ONNX Runtime's dynamic int8 quantization, torch bf16 autocast (oneDNN), OpenVINO fp32, and
OpenVINO int4 weights (group-wise, 128 per group).

For batch 1 and 32: median ms per call (interleaved runs), the ratios to eager and to onnx, the largest
action difference from eager, the start-up cost (export / compress / compile seconds) each pays once, and the
resident memory the fp32 and low-precision runtimes hold once built (rss_growth_mb).
"""
from __future__ import annotations

import gc
import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from flowpolicy.policy.allocator import release_freed_memory
from flowpolicy.policy.cpu_units import int8_dot_emulated
from flowpolicy.policy.fold import fold_policy
from flowpolicy.policy.onnx_backend import OnnxPolicy, export_onnx, open_session
from flowpolicy.policy.openvino_backend import LowPrecisionError, OpenVinoPolicy

from .nfe import example_inputs, make_policies
from .timing import interleaved, median_ms


def _torch_call(fn, inputs, autocast: bool = False):
    def call():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            return fn(inputs[0], inputs[1], noise=inputs[2]).float().numpy()
    return call


def _numpy_call(run, inputs):
    arrays = [x.numpy() for x in inputs]
    return lambda: run(*arrays)


def _timed(build):
    t0 = time.perf_counter()
    out = build()
    return out, time.perf_counter() - t0


def _rss_mb() -> float:
    """Resident memory after handing freed heap back to the kernel, so that growth counts what is held."""
    gc.collect()
    release_freed_memory()
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _ort_int8_dynamic(folded):
    """ONNX Runtime's dynamic quantization (int8 weights, activations quantized per call)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as d:
        src, dst = Path(d, "fp32.onnx"), Path(d, "int8.onnx")
        src.write_bytes(export_onnx(folded))
        # 7-bit weights where the CPU has no VNNI, as ONNX Runtime advises: its u8 x s8 kernels there saturate
        quantize_dynamic(src, dst, weight_type=QuantType.QInt8, reduce_range=int8_dot_emulated())
        session = open_session(dst.read_bytes())  # the same session options as the onnx backend's
    return lambda p, a, n: session.run(None, {"points": p, "agent_pos": a, "noise": n})[0]


def _openvino_plain(folded, mode: str):
    """OpenVINO at fp32, or with int4 weights (NNCF, group size 128, smaller layers left int8)."""
    import contextlib
    import logging

    import nncf
    import openvino as ov
    from nncf.quantization.advanced_parameters import AdvancedCompressionParameters, GroupSizeFallbackMode

    model = ov.convert_model(io.BytesIO(export_onnx(folded)))
    if mode == "int4":
        logging.getLogger("nncf").setLevel(logging.ERROR)  # not nncf.set_log_level: it re-levels other handlers
        with contextlib.redirect_stdout(io.StringIO()):
            model = nncf.compress_weights(
                model, mode=nncf.CompressWeightsMode.INT4_SYM, ratio=1.0, group_size=128,
                advanced_parameters=AdvancedCompressionParameters(group_size_fallback_mode=GroupSizeFallbackMode.IGNORE))
    compiled = ov.Core().compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": torch.get_num_threads(),
                                                      "PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"})
    request = compiled.create_infer_request()
    return lambda p, a, n: np.array(request.infer({"points": p, "agent_pos": a, "noise": n})[0])


def run(preset: str = "paper", n_points: int = 512, batches: tuple[int, ...] = (1, 32), runs: int = 20,
        compile: bool = True, low_precision: bool = True, candidates: bool = False) -> dict:
    plain = make_policies(preset, n_points, "cpu")["flowpolicy"]
    folded, fold_s = _timed(lambda: fold_policy(plain))
    startup = {"eager": 0.0, "folded": fold_s}
    rss = {}  # MB the runtime holds once built (its weights, compiled kernels and arenas)
    before = _rss_mb()
    onnx, s = _timed(lambda: OnnxPolicy.build(folded))
    startup["onnx"], rss["onnx"] = fold_s + s, _rss_mb() - before
    numpy_runs = {"onnx": onnx.run}
    if low_precision:
        for precision in ("bf16", "int8"):
            before = _rss_mb()
            try:
                lowp, s = _timed(lambda: OpenVinoPolicy.build(folded, precision, static_batches=(1, max(batches))))
            except LowPrecisionError as e:
                startup[precision] = str(e)
                continue
            numpy_runs[precision], startup[precision], rss[precision] = lowp.run, fold_s + s, _rss_mb() - before
    if candidates:
        for name, build in (("ort-int8-dynamic", lambda: _ort_int8_dynamic(folded)),
                            ("openvino-fp32", lambda: _openvino_plain(folded, "fp32")),
                            ("openvino-int4", lambda: _openvino_plain(folded, "int4"))):
            numpy_runs[name], s = _timed(build)
            startup[name] = fold_s + s
        startup["torch-bf16-autocast"] = fold_s
    compiled = None
    if compile:
        compiled = torch.compile(folded.predict_action, dynamic=False)
    out: dict = {"preset": preset, "n_points": n_points, "threads": torch.get_num_threads(), "runs": runs,
                 "startup_s": startup, "rss_growth_mb": rss, "batches": {}}
    for b in batches:
        inputs = example_inputs(plain, b, "cpu")
        fns = {"eager": _torch_call(plain.predict_action, inputs), "folded": _torch_call(folded.predict_action, inputs)}
        fns.update({name: _numpy_call(fn, inputs) for name, fn in numpy_runs.items()})
        if candidates:
            fns["torch-bf16-autocast"] = _torch_call(folded.predict_action, inputs, autocast=True)
        if compiled is not None:
            fns["compiled"] = _torch_call(compiled, inputs)
            t0 = time.perf_counter()
            fns["compiled"]()  # the first call compiles for this batch size
            startup[f"compiled_b{b}"] = startup["folded"] + time.perf_counter() - t0
        n = runs if b == 1 else max(3, runs // 4)
        times = interleaved(fns, n, warmup=2)
        ref = fns["eager"]()
        eager_ms, onnx_ms = median_ms(times["eager"]), median_ms(times["onnx"])
        row = {}
        for name, fn in fns.items():
            ms = median_ms(times[name])
            row[name] = {"ms": ms, "speedup_vs_eager": eager_ms / ms, "speedup_vs_onnx": onnx_ms / ms,
                         "max_abs_diff": float(np.abs(fn() - ref).max())}
        out["batches"][str(b)] = row
    ms_b1 = {k: v["ms"] for k, v in out["batches"][str(batches[0])].items()}
    out["fastest_b1"] = min(ms_b1, key=ms_b1.get)
    return out
