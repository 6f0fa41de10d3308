"""Markdown for the README's performance section, generated from `fp-bench all` and `fp-bench backends` JSON.

`fp-bench all --readme README.md` replaces the text between the fp-bench markers below with the new table, and
`fp-bench backends --readme README.md` the low-precision table between its own markers, so the figures in the
README are always the output of one run of the command each names.
"""
from __future__ import annotations

from pathlib import Path

START, END = "<!-- fp-bench:start -->", "<!-- fp-bench:end -->"
BACKENDS_START, BACKENDS_END = "<!-- fp-bench-backends:start -->", "<!-- fp-bench-backends:end -->"
PRECISION = {"eager": "fp32", "folded": "fp32", "onnx": "fp32", "bf16": "bf16", "int8": "int8 weights",
             "compiled": "fp32", "ort-int8-dynamic": "int8", "torch-bf16-autocast": "bf16", "openvino-fp32": "fp32",
             "openvino-int4": "int4 weights"}


def _f(x: float, digits: int = 1) -> str:
    return f"{x:.{digits}f}"


def render(r: dict, command: str) -> str:
    m, n, s, t, p = r["machine"], r["nfe"], r["serve"], r["throughput"], r["pipeline"]
    pts = {q["streams"]: q for q in t["points"]}
    lines = [
        f"Measured by `{command}` on {m['date']}: {m['machine']} CPU, torch {m['torch']}, "
        f"{m['threads']} torch thread(s), preset `{r['preset']}` (random weights; speed does not depend on them). "
        "Medians; every ratio comes from variants interleaved in the same run.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| one-step FlowPolicy, batch 1 (plain eager) | {_f(n['flowpolicy_ms'])} ms |",
        f"| DDIM-10 baseline, batch 1 (plain eager) | {_f(n['ddim10_ms'])} ms ({_f(n['speedup'])}x slower) |",
        f"| one-step FlowPolicy, batch 1, as served (folded network in ONNX Runtime) | {_f(n['optimized_ms'])} ms "
        f"({_f(n['speedup_vs_plain_b1'], 2)}x vs plain, max action diff {n['max_abs_diff']:.1e}) |",
        *([f"| one-step FlowPolicy, batch 1, folded torch network | {_f(n['folded_ms'])} ms "
           f"({_f(n['speedup_folded_vs_plain_b1'], 2)}x vs plain) |"] if "folded_ms" in n else []),
        f"| batch 32, plain -> as served | {_f(t['plain_b32_ms'])} -> {_f(t['optimized_b32_ms'])} ms "
        f"({_f(t['speedup_vs_plain_b32'], 2)}x" + (f"; folded torch {_f(t['folded_b32_ms'])} ms" if "folded_b32_ms" in t else "")
        + ") |",
    ]
    be = r.get("backends")
    if be:  # older JSONs have no backend comparison
        b1, b32 = be["batches"]["1"], be["batches"]["32"]
        names = [k for k in ("eager", "folded", "onnx", "bf16", "int8") if k in b1]
        lines.append(f"| backends, batch 1 / 32 ({', '.join(names)}) | "
                     + "; ".join(f"{k} {_f(b1[k]['ms'])} / {_f(b32[k]['ms'])} ms" for k in names)
                     + f" (ONNX export at load: {_f(be['startup_s']['onnx'] - be['startup_s']['folded'])} s) |")
    lines += [
        f"| Act over gRPC, one stream (p50 / p99) | {_f(s['grpc_p50_ms'], 2)} / {_f(s['grpc_p99_ms'], 2)} ms |",
        f"| same call in-process (p50) | {_f(s['inproc_p50_ms'], 2)} ms |",
        f"| bare gRPC ping-pong, same payload (p50) | {_f(s['floor_p50_ms'], 3)} ms |",
        f"| serving overhead / transport floor | {_f(s['overhead_ratio'], 2)} |",
        *([f"| ping-pong with a {_f(s['think_ms'], 2)} ms pass on a worker thread (p50) | "
           f"{_f(s['floor_think_p50_ms'], 2)} ms |"] if "floor_think_p50_ms" in s else []),
        *([f"| where the gRPC call's time goes (p50 ms) | " + ", ".join(
            f"{k.replace('_', ' ')} {v:.3f}" for k, v in s["breakdown_p50_ms"].items()) + " |"]
          if "breakdown_p50_ms" in s else []),
        f"| batching gain at {t['reference_streams']} streams (on / off) | {_f(t['batching_gain'], 2)}x |",
        f"| served / bare forward at {t['reference_streams']} streams | {_f(t['efficiency'], 2)} |",
        f"| observation step at 128x128 / 84x84 (step + render + cloud + crop + FPS) | "
        f"{_f(p['128']['total_ms'], 2)} / {_f(p['84']['total_ms'], 2)} ms |",
    ]
    for run in r["train"]["runs"]:
        lines.append(f"| training, {run['preset']} {run['method']}, {run['n_points']} points, batch {run['batch_size']} | "
                     f"{_f(run['steps_per_s'], 2)} steps/s |")
    lines += ["", "| streams | actions/s batching on | off | mean batch | p50 ms on | p99 ms on |", "|---|---|---|---|---|---|"]
    for k in sorted(pts):
        q = pts[k]
        lines.append(f"| {k} | {_f(q['served_actions_per_s_on'])} | {_f(q['served_actions_per_s_off'])} | "
                     f"{_f(q['mean_batch_size'])} | {_f(q['p50_ms_on'])} | {_f(q['p99_ms_on'])} |")
    return "\n".join(lines)


def render_backends(r: dict, command: str, machine: dict) -> str:
    """The backends side by side: ms at batch 1 and 32, ratios to onnx fp32, action difference, start-up."""
    b1, b32 = r["batches"]["1"], r["batches"]["32"]
    units = ", ".join(machine.get("cpu_units") or []) or "no bf16 / int8 units"
    lines = [f"Measured by `{command}` on {machine['date']}: {machine['machine']} CPU ({units}), torch {machine['torch']}, "
             f"{r['threads']} thread(s), preset `{r['preset']}`, {r['n_points']} points (random weights). Medians of "
             "interleaved calls; `bf16` and `int8` are what `fp-serve --backend bf16|int8` serves, the other "
             "low-precision rows are designs measured and not kept (docs/serving.md, Low precision).",
             "", "| backend | precision | batch 1 ms | vs onnx | batch 32 ms | vs onnx | max action diff vs eager | "
             "start-up s |", "|---|---|---|---|---|---|---|---|"]
    for k in sorted(b1, key=lambda k: b1[k]["ms"]):
        start = r["startup_s"].get(k)
        lines.append(f"| {k} | {PRECISION.get(k, '?')} | {_f(b1[k]['ms'], 2)} | {_f(b1[k]['speedup_vs_onnx'], 2)}x | "
                     f"{_f(b32[k]['ms'], 1)} | {_f(b32[k]['speedup_vs_onnx'], 2)}x | "
                     f"{max(b1[k]['max_abs_diff'], b32[k]['max_abs_diff']):.1e} | "
                     f"{_f(start, 1) if isinstance(start, float) else '-'} |")
    return "\n".join(lines)


def update_readme(path: str | Path, markdown: str, start: str = START, end: str = END) -> None:
    path = Path(path)
    text = path.read_text()
    if start not in text or end not in text:
        raise ValueError(f"{path}: no {start} ... {end} markers to replace")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{start}\n{markdown}\n{end}{tail}")
