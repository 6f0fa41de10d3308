"""Rewrites the tables of docs/RESULTS.md from the result JSONs alone.

A table sits between `<!-- fp-bench results: NAME -->` and `<!-- end of fp-bench results: NAME -->`; a rebuild
rewrites what is between the two and leaves the rest of the file, written by people, as it is (a table whose
markers are missing is added at the end). Success is the mean +- std of the per-seed success rates over the
evaluation seeds, from the fixed final EMA checkpoint.
"""
from __future__ import annotations

import os
from pathlib import Path

from flowpolicy.policy.cpu_units import BF16_UNITS

from .results_stages import FLOW_FIELDS, ResultsError, read_json

NAMES = {"flowpolicy": "FlowPolicy (one-step)", "ddim": "DDIM baseline", "expert": "scripted expert"}
RUN_KEYS = {"task", "method", "train_seed", "nfe", "success_mean", "success_std", "success_per_seed", "successes",
            "episodes", "inference_ms", "train_seconds", "steps", "commands"}
EXPERT_KEYS = {"task", "method", "success_mean", "success_std", "success_per_seed", "commands"}
PROBE_KEYS = {"name", "task", "method", "train_seed", "steps", "batch_size", "lr", "validation", "train_seconds"}


def load(path: Path, keys: set[str]) -> dict:
    """A record with at least `keys` (and a known method), or one clear error naming the file."""
    rec = read_json(path)
    missing = sorted(keys - set(rec)) if isinstance(rec, dict) else sorted(keys)
    if missing or rec.get("method") not in NAMES:
        raise ResultsError(f"{path}: not a result record (no {', '.join(missing) or 'known method'})")
    return rec


def load_results(docs: Path) -> tuple[dict[tuple, dict], dict[str, dict]]:
    """<docs>/*.json -> ({(task, method, train seed): record}, {task: the scripted expert's record})."""
    runs, experts = {}, {}
    for path in sorted(docs.glob("*.json")):
        if path.name.endswith("__expert.json"):
            rec = load(path, EXPERT_KEYS)
            experts[rec["task"]] = rec
        else:
            rec = load(path, RUN_KEYS)
            runs[(rec["task"], rec["method"], rec["train_seed"])] = rec
    return runs, experts


def load_probes(folder: Path) -> list[dict]:
    return [load(p, PROBE_KEYS) for p in sorted(folder.glob("*__*__s*__*.json"))] if folder.is_dir() else []


def _label(key: tuple) -> str:
    return f"{key[0]}/{key[1]}/s{key[2]}"


def _pct(rec: dict) -> str:
    return f"{100 * rec['success_mean']:.1f} +- {100 * rec['success_std']:.1f}"


def _of(runs: dict, task: str, method: str) -> list[dict]:
    return [rec for (t, m, _), rec in runs.items() if (t, m) == (task, method)]


def _rate(runs: dict, task: str, method: str) -> float | None:
    """The success % of `method`'s one run on `task` in `runs`; None while it is pending."""
    rec = next(iter(_of(runs, task, method)), None)
    return None if rec is None else 100 * rec["success_mean"]


def _mean_se(xs: list[float]) -> str:
    """'mean +x points, standard error y' of per-task differences (no standard error of a single one)."""
    import numpy as np
    se = f", standard error {np.std(xs, ddof=1) / np.sqrt(len(xs)):.1f}" if len(xs) > 1 else ""
    return f"mean {np.mean(xs):+.1f} points{se}"


def summary_table(runs: dict, experts: dict, tasks: list[str]) -> list[str]:
    """Per task: each method's mean over its finished training seeds, beside the expert; then the means."""
    import numpy as np
    out, means = ["| task | FlowPolicy (NFE 1) | DDIM (NFE 10) | scripted expert |", "|---|---|---|---|"], {}
    for task in tasks:
        cells = []
        for method in ("flowpolicy", "ddim"):
            vals = [rec["success_mean"] for rec in _of(runs, task, method)]
            cells.append("pending" if not vals else f"{100 * vals[0]:.1f}" if len(vals) == 1 else
                         f"{100 * np.mean(vals):.1f} +- {100 * np.std(vals):.1f} ({len(vals)} training seeds)")
            means.setdefault(method, []).extend([float(np.mean(vals))] if vals else [])
        cells.append(f"{100 * experts[task]['success_mean']:.1f}" if task in experts else "pending")
        out.append(f"| {task} | " + " | ".join(cells) + " |")
    for method, vals in means.items():
        if vals:
            out.append(f"\nMean success of {NAMES[method]} over the {len(vals)} finished task(s): "
                       f"**{100 * np.mean(vals):.1f}%**" + ("" if len(vals) == len(tasks) else
                                                            f" ({len(tasks) - len(vals)} task(s) pending)"))
    return out


def top5_table(runs: dict, tasks: list[str]) -> list[str]:
    """Per task and method: the paper's top-5 in-training figure, the fixed final-checkpoint one in parentheses."""
    import numpy as np
    out = ["| task | FlowPolicy top-5 (fixed) | DDIM top-5 (fixed) |", "|---|---|---|"]
    for task in tasks:
        cells = []
        for method in ("flowpolicy", "ddim"):
            recs = [rec for rec in _of(runs, task, method) if rec.get("protocol_top5") is not None]
            cells.append(f"{100 * np.mean([r['protocol_top5'] for r in recs]):.1f} "
                         f"({100 * np.mean([r['success_mean'] for r in recs]):.1f})" if recs else "-")
        out.append(f"| {task} | " + " | ".join(cells) + " |")
    return out


def runs_table(runs: dict, experts: dict, tasks: list[str]) -> list[str]:
    out = ["| task | method | train seed | NFE | success % (mean +- std over env seeds) | per env seed | "
           "inference ms (p50) | training time | steps | held-out action MSE (last) | top-5 protocol % |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    seeds = lambda rec: " / ".join(f"{100 * v:.0f}" for v in rec["success_per_seed"].values())   # noqa: E731
    for (task, method, seed), rec in sorted(runs.items(), key=lambda kv: (tasks.index(kv[0][0]), *kv[0][1:])):
        mse = [f"{h['val_mse']:.4f}" for h in rec.get("history", []) if "val_mse" in h] or ["-"]
        top5 = "-" if rec.get("protocol_top5") is None else f"{100 * rec['protocol_top5']:.1f}"
        out.append(f"| {task} | {NAMES[method]} | {seed} | {rec['nfe']} | {_pct(rec)} ({rec['successes']}/"
                   f"{rec['episodes']}) | {seeds(rec)} | {rec['inference_ms']['p50']:.1f} | "
                   f"{rec['train_seconds'] / 60:.1f} min | {rec['steps']} | {mse[-1]} | {top5} |")
    return out + [f"| {t} | scripted expert | - | - | {_pct(experts[t])} | {seeds(experts[t])} | - | - | - | - | - |"
                  for t in tasks if t in experts]


SPEC_FIELDS = ("n_points", "n_obs_steps", "horizon", "n_action_steps")   # what each call sees and predicts


def probe_spec(p: dict) -> dict:
    """A probe's training demos, points per cloud, observation history, horizon and --n-action-steps: its
    record's, or for a record written before it held them, what its recorded fp-collect and fp-train commands set
    (fp-collect gathers the demos and one held-out episode)."""
    import shlex
    collect = shlex.split(p["commands"]["collect"])
    demos = p.get("demos") or int(collect[collect.index("--episodes") + 1]) - 1
    if all(k in p for k in SPEC_FIELDS):
        return {"demos": demos, **{k: p[k] for k in SPEC_FIELDS}}
    from flowpolicy.policy.train_cli import build_parser
    args, _ = build_parser().parse_known_args(shlex.split(p["commands"]["train"])[1:])
    return {"demos": demos, "n_points": args.n_points or int(collect[collect.index("--n-points") + 1]),
            "n_obs_steps": args.n_obs_steps, "horizon": args.horizon, "n_action_steps": args.n_action_steps}


def compiled_search(probe: dict) -> bool:
    """Whether a probe trained with fp-train --compile-search; a record from before the field says so in its
    train command."""
    return probe.get("compile_search", "--compile-search" in probe["commands"]["train"].split())


def probe_table(probes: list[dict]) -> list[str]:
    """The recorded probes, by task; a FlowPolicy probe's delta_t cell names its other non-default settings."""
    from flowpolicy.policy.config import ConsistencyConfig as ref, NetworkConfig, PolicySpec
    from flowpolicy.sim_worker.tasks import keeps_table
    octaves = NetworkConfig.fourier_octaves      # a record from before the field has the default
    out = ["| task | method | probe | table in cloud | demos / points / history / horizon / executed | train seed | steps | "
           "batch | lr | delta_t | validation success % (per env seed) | held-out action MSE (last) | training time |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in sorted(probes, key=lambda p: (p["task"], p["method"], p["name"], p["train_seed"])):
        v, f = p["validation"], {k: p.get(k, getattr(ref, k)) for k in FLOW_FIELDS}
        said = {"target": f"target {f['target']}", "prediction": f"predicts the {f['prediction']}",
                "num_segments": f"{f['num_segments']} segment" + ("s" if f["num_segments"] != 1 else ""),
                "pair_limit": f"pairs within their {f['pair_limit']}", "alpha": f"alpha {f['alpha']:g}"}
        flow = ", ".join([f"{f['delta_t']:g}"] + [said[k] for k in said if f[k] != getattr(ref, k)])
        seeds = ", ".join(f"{100 * x:.0f}" for x in v["success_per_seed"].values() if x is not None)
        mse = "-" if p.get("final_val_mse") is None else f"{p['final_val_mse']:.4f}"
        table = "-" if not p.get("crop") else "yes" if keeps_table(p["crop"]) else "no"
        sp = probe_spec(p)
        executed = PolicySpec(sp["n_points"], 1, 1, sp["horizon"], sp["n_obs_steps"], sp["n_action_steps"])
        ran = "" if p.get("action_steps") is None else f"{p['action_steps']} of "   # fp-eval --action-steps
        spec = f"{sp['demos']} / {sp['n_points']} / {sp['n_obs_steps']} / {sp['horizon']} / {ran}{executed.executed_steps}"
        out.append(f"| {p['task']} | {p['method']} | {p['name']} | {table} | {spec} | {p['train_seed']} | "
                   f"{p['steps']} | "
                   f"{p['batch_size']} | {p['lr']:g} | {flow if p['method'] == 'flowpolicy' else '-'} | "
                   f"{100 * v['success_mean']:.1f} ({seeds}; {v['successes']}/{v['episodes']}) | {mse} | "
                   f"{p['train_seconds'] / 60:.1f} min{', ' + p['precision'] if p.get('precision', 'fp32') != 'fp32' else ''}"
                   f"{f', shift {100 * shift:g} cm' if (shift := p.get('augment_shift', 0.0)) else ''}"
                   f"{f', {pool}-pooled' if (pool := p.get('point_pooling', 'max')) != 'max' else ''}"
                   f"{f', {enc} features' if (enc := p.get('point_encoding', 'xyz')) != 'xyz' else ''}"
                   f"{f' ({k} octaves)' if enc == 'fourier' and (k := p.get('fourier_octaves', octaves)) != octaves else ''}"
                   f"{', hand frame' if p.get('point_frame', 'world') == 'hand' else ''}"
                   f"{', compiled search' if compiled_search(p) else ''} |")
    return out


PRECISIONS = ("eager", "bf16", "int8")  # fp-eval --backend, fp32 first


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre, half = p + z * z / (2 * n), z * ((p * (1 - p) + z * z / (4 * n)) / n) ** 0.5
    return max(0.0, (centre - half) / (1 + z * z / n)), min(1.0, (centre + half) / (1 + z * z / n))


def load_precision(folder: Path) -> dict[str, dict[str, dict]]:
    """<folder>/TASK__BACKEND.json (fp-eval summaries) -> {task: {backend: summary}}."""
    out: dict[str, dict[str, dict]] = {}
    for path in sorted(folder.glob("*__*.json")) if folder.is_dir() else []:
        rec = read_json(path)
        if not isinstance(rec, dict) or not {"task", "episodes", "policy"} <= set(rec):
            raise ResultsError(f"{path}: not an fp-eval summary")
        out.setdefault(rec["task"], {})[path.stem.split("__", 1)[1]] = rec
    return out


def _outcomes(rec: dict) -> dict[tuple, bool]:
    return {(e["seed"], e["episode"]): bool(e["success"]) for e in rec["episodes"]}


def precision_table(evals: dict[str, dict[str, dict]]) -> list[str]:
    """Per task: fp32's successes with their 95% interval, then each low precision's on the same episodes, whether
    it lies in that interval, how many episodes changed outcome, what served (the gate may fall back to fp32)."""
    if not evals:
        return ["None yet."]
    lines = ["| task | checkpoint | fp32 (eager) | bf16 | int8 | policy p50 ms eager / bf16 / int8 |",
             "|---|---|---|---|---|---|"]
    for task, recs in sorted(evals.items()):
        ref = recs.get("eager")
        if ref is None:
            continue
        base = _outcomes(ref)
        k = sum(base.values())
        lo, hi = wilson(k, len(base))
        cells = [f"{k}/{len(base)} = {100 * k / len(base):.1f}% (95% CI {100 * lo:.1f}-{100 * hi:.1f})"]
        for backend in PRECISIONS[1:]:
            rec = recs.get(backend)
            if rec is None:
                cells.append("-")
                continue
            got = _outcomes(rec)
            if set(got) != set(base):
                raise ResultsError(f"{task}: the {backend} evaluation ran other episodes than fp32's")
            j = sum(got.values())
            served = rec["policy"].get("precision", "?")
            verdict = "within" if lo - 1e-9 <= j / len(got) <= hi + 1e-9 else "OUTSIDE"
            flipped = sum(got[e] != base[e] for e in base)
            cells.append(f"{j}/{len(got)} = {100 * j / len(got):.1f}%, {verdict}; {flipped} episodes changed"
                         + ("" if served == backend else f"; served {served} (gate)"))
        lat = " / ".join(f"{recs[b]['latency_ms']['p50']:.2f}" if b in recs else "-" for b in PRECISIONS)
        lines.append(f"| {task} | `{ref['policy'].get('ckpt', '?')}` | " + " | ".join(cells) + f" | {lat} |")
    return lines


def commands(runs: dict, experts: dict) -> list[str]:
    """Each run's recorded commands, then each expert's, as code blocks."""
    blocks = [(_label(k), [runs[k]["commands"][c] for c in ("collect", "train", "eval")]) for k in sorted(runs)]
    blocks += [(f"{t}/expert", experts[t]["commands"]["eval"]) for t in sorted(experts)]
    return [line for name, cmds in blocks for line in (f"**{name}**", "```", *cmds, "```")]


TITLES = {"summary": "Summary (success %, fixed final checkpoint)", "protocol-figure": "The paper's protocol figure",
          "probes": "Probes on validation layouts", "runs": "Every run", "pending": "Pending runs",
          "commands": "Reproduce", "low-precision": "Low precision", "test-set": "The test set",
          "test-pending": "Pending test runs", "test-set-demos20": "The test set with 20 demos",
          "test-pending-demos20": "Pending runs of the test set with 20 demos",
          "test-set-s1": "The test set at training seed 1", "test-pending-s1": "Pending runs at training seed 1",
          "test-seeds-s1": "The test set's two training seeds side by side",
          "test-set-shift2cm": "The test set with the scene shift of 2 cm",
          "test-pending-shift2cm": "Pending runs of the test set with the scene shift",
          "test-against-shift2cm": "The test set with and without the scene shift",
          "test-set-fourier2-shift2cm-s1": "The test set with two octaves at training seed 1",
          "test-pending-fourier2-shift2cm-s1": "Pending runs with two octaves at training seed 1",
          "test-seeds-fourier2-shift2cm-s1": "Two octaves' two training seeds side by side",
          "dev-against-shift2cm": "The development tasks with and without the scene shift",
          "dev-against-fourier-shift2cm": "The development tasks with and without Fourier features",
          "dev-against-fourier2-shift2cm": "The development tasks with and without 2 octaves and the compiled search"}


def fill(text: str, name: str, lines: list[str], where: Path) -> str:
    """`text` with the table `name` between its markers replaced by `lines` (added at the end if it has none)."""
    start, end = f"<!-- fp-bench results: {name} -->", f"<!-- end of fp-bench results: {name} -->"
    i, j = text.find(start), text.find(end)
    block = "\n".join([start, *lines, end])
    if i < 0 and j < 0:
        return text.rstrip("\n") + f"\n\n## {TITLES.get(name, name)}\n\n{block}\n"
    if i < 0 or j < i or text.count(start) + text.count(end) > 2:    # never guess where the prose ends
        raise ResultsError(f"{where}: the markers of table {name!r} are not one start/end pair; mend them")
    return text[:i] + block + text[j + len(end):]


def test_table(runs: dict, experts: dict, groups: dict[str, str], paper: dict[str, tuple]) -> list[str]:
    """The test set by difficulty group: per task each method's fixed-checkpoint success with its 95% Wilson
    interval (over every evaluation episode), the top-5 protocol figure, training minutes; then per group the
    means beside the paper's, and the test-set means."""
    import numpy as np

    def cell(rec):
        lo, hi = wilson(rec["successes"], rec["episodes"])
        return f"{100 * rec['success_mean']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"

    out = ["| group | task | FlowPolicy % [95% CI] | DDIM % [95% CI] | FlowPolicy / DDIM top-5 (optimistic) | "
           "scripted expert | training min (FlowPolicy / DDIM) |", "|---|---|---|---|---|---|---|"]
    means: dict[str, dict[str, list[float]]] = {}
    for group in paper:
        for task in [t for t, g in groups.items() if g == group]:
            recs = {m: next(iter(_of(runs, task, m)), None) for m in ("flowpolicy", "ddim")}
            for m, rec in recs.items():
                if rec is not None:
                    means.setdefault(group, {}).setdefault(m, []).append(rec["success_mean"])
            top5 = " / ".join("-" if r is None or r.get("protocol_top5") is None else f"{100 * r['protocol_top5']:.1f}"
                              for r in recs.values())
            mins = " / ".join("-" if r is None else f"{r['train_seconds'] / 60:.1f}" for r in recs.values())
            exp = f"{100 * experts[task]['success_mean']:.1f}" if task in experts else "pending"
            out.append(f"| {group} | {task} | " + " | ".join("pending" if r is None else cell(r) for r in recs.values())
                       + f" | {top5} | {exp} | {mins} |")
    out += ["", "| group | tasks finished (FlowPolicy / DDIM) | FlowPolicy mean % | DDIM mean % | "
            "paper FlowPolicy / DP3 (top-5 protocol) |", "|---|---|---|---|---|"]
    every: dict[str, list[float]] = {}
    for group, (fp, dp3, n_paper) in paper.items():
        n = sum(g == group for g in groups.values())
        got = means.get(group, {})
        cells = [f"{100 * np.mean(got[m]):.1f}" if got.get(m) else "pending" for m in ("flowpolicy", "ddim")]
        done = " / ".join(f"{len(got.get(m, []))} of {n}" for m in ("flowpolicy", "ddim"))
        out.append(f"| {group} | {done} | {cells[0]} | {cells[1]} | {fp} / {dp3} ({n_paper} tasks) |")
        for m in ("flowpolicy", "ddim"):
            every.setdefault(m, []).extend(got.get(m, []))
    for m in ("flowpolicy", "ddim"):
        if every.get(m):
            out.append(f"\nTest-set mean of {NAMES[m]} over {len(every[m])} of {len(groups)} task(s): "
                       f"**{100 * np.mean(every[m]):.1f}%**")
    if runs:
        out.append("\n" + trained_on(runs.values()))
    return out


def trained_on(recs) -> str:
    """Which machines trained the runs, from each record's `machine`: cpu id, its bf16 units, how many runs and
    their training minutes; training minutes depend on the machine, and one table's runs may span several."""
    minutes: dict[tuple[str, str], list[float]] = {}
    for rec in recs:
        m = rec.get("machine") or {}
        units = ", ".join(u for u in m.get("cpu_flags", ()) if u in BF16_UNITS) or "no bf16 units"
        minutes.setdefault((m.get("cpu_id") or "unknown", units), []).append(rec["train_seconds"] / 60)
    parts = [f"{cpu} ({units}) {len(xs)} run(s), {min(xs):.1f} to {max(xs):.1f} min"
             for (cpu, units), xs in sorted(minutes.items())]
    return "Trained on (cpu id, its bf16 units): " + "; ".join(parts) + "."


def seeds_table(first: dict, second: dict, seeds: tuple[int, int], groups: dict[str, str],
                paper: dict[str, tuple]) -> list[str]:
    """Two test tables of one recipe at two training seeds side by side: per task each method's success at each
    seed and the two-seed mean; then, over the tasks with all four runs, the group means beside the paper's, the
    test-set means, the per-task gap between the methods with its standard error, and how far one method's
    figure moves from seed to seed."""
    import numpy as np

    def pair(a, b):
        return " / ".join("pending" if x is None else f"{x:.1f}" for x in (a, b))

    s0, s1 = seeds
    out = [f"| group | task | FlowPolicy s{s0} / s{s1} % | DDIM s{s0} / s{s1} % | two-seed mean, FlowPolicy / DDIM % |",
           "|---|---|---|---|---|"]
    both: dict[str, list[tuple[float, float]]] = {}
    moves: dict[str, list[float]] = {"flowpolicy": [], "ddim": []}
    for group in paper:
        for task in [t for t, g in groups.items() if g == group]:
            r = {m: (_rate(first, task, m), _rate(second, task, m)) for m in ("flowpolicy", "ddim")}
            done = all(x is not None for xs in r.values() for x in xs)
            means = {m: float(np.mean(xs)) for m, xs in r.items()} if done else {}
            for m, (a, b) in r.items():
                if a is not None and b is not None:
                    moves[m].append(abs(a - b))
            if done:
                both.setdefault(group, []).append((means["flowpolicy"], means["ddim"]))
            mean = f"{means['flowpolicy']:.1f} / {means['ddim']:.1f}" if done else "pending"
            out.append(f"| {group} | {task} | {pair(*r['flowpolicy'])} | {pair(*r['ddim'])} | {mean} |")
    out += ["", "| group | tasks with both seeds of both methods | FlowPolicy mean % | DDIM mean % | "
            "paper FlowPolicy / DP3 (top-5 protocol) |", "|---|---|---|---|---|"]
    for group, (fp, dp3, _) in paper.items():
        got = both.get(group, [])
        cells = [f"{np.mean([x[i] for x in got]):.1f}" if got else "pending" for i in (0, 1)]
        out.append(f"| {group} | {len(got)} of {sum(g == group for g in groups.values())} | {cells[0]} | {cells[1]} "
                   f"| {fp} / {dp3} |")
    every = [x for got in both.values() for x in got]
    if every:
        out.append(f"\nOver the {len(every)} of {len(groups)} task(s) with both seeds of both methods: FlowPolicy "
                   f"**{np.mean([f for f, _ in every]):.1f}%**, DDIM **{np.mean([d for _, d in every]):.1f}%**; "
                   f"FlowPolicy minus DDIM per task, two-seed means: {_mean_se([f - d for f, d in every])}.")
    for m, xs in moves.items():
        if xs:
            out.append(f"\n{NAMES[m]}, seed s{s0} to s{s1} on the same task: median move {np.median(xs):.1f} points, "
                       f"largest {max(xs):.1f} ({len(xs)} task(s)).")
    return out


def recipe_table(first: dict, second: dict, recipe: str, groups: dict[str, str],
                 base: str = "the test set") -> list[str]:
    """A table at a later recipe set against the one it was declared beside (`base`: its name; the same training
    seed, demos and evaluation episodes): per task each method's success in both and the change; then, over the
    tasks with both, each method's change per task with its standard error, and the gap between the methods at
    the recipe with its standard error, the figures its declared rule reads."""
    import numpy as np

    def cells(a, b):
        pair = " / ".join("pending" if x is None else f"{x:.1f}" for x in (a, b))
        return f"{pair} | " + ("pending" if a is None or b is None else f"{b - a:+.1f}")

    def mean_se(xs):
        return f"{_mean_se(xs)} ({len(xs)} of {len(groups)} task(s))"

    short = base.removeprefix("the ")
    out = [f"| group | task | FlowPolicy {short} / {recipe} % | change | DDIM {short} / {recipe} % | change |",
           "|---|---|---|---|---|---|"]
    pairs: dict[str, list[tuple[float, float]]] = {"flowpolicy": [], "ddim": []}
    gaps = []
    for group in dict.fromkeys(groups.values()):
        for task in [t for t, g in groups.items() if g == group]:
            r = {m: (_rate(first, task, m), _rate(second, task, m)) for m in ("flowpolicy", "ddim")}
            for m, (a, b) in r.items():
                if a is not None and b is not None:
                    pairs[m].append((a, b))
            if r["flowpolicy"][1] is not None and r["ddim"][1] is not None:
                gaps.append(r["flowpolicy"][1] - r["ddim"][1])
            out.append(f"| {group} | {task} | {cells(*r['flowpolicy'])} | {cells(*r['ddim'])} |")
    for m, got in pairs.items():
        if got:
            out.append(f"\n{NAMES[m]}, {recipe} minus {base} per task: {mean_se([b - a for a, b in got])}; "
                       f"means over those tasks {np.mean([a for a, _ in got]):.1f}% and "
                       f"**{np.mean([b for _, b in got]):.1f}%**.")
    if gaps:
        out.append(f"\nAt {recipe}, FlowPolicy minus DDIM per task: {mean_se(gaps)}.")
    return out


def build_test(report: Path, docs: Path, declared: list, command: str, data, suffix: str = "",
               beside: Path | None = None, against: Path | None = None, base: str = "the test set") -> Path:
    """Rewrites the test-set tables of `report` from <docs>/*.json (the test matrix's records): the table by
    group, and the test runs still pending with the `command` that runs them; `suffix`: their markers' suffix
    (test-set<suffix>, test-pending<suffix>), for a second test table beside the first; `beside`: the records of
    the same recipe at another training seed, set side by side with these in the table test-seeds<suffix>;
    `against`: the records of the test table these (a later recipe's) are set against in the table
    test-against<suffix>; `base`: what that table calls its recipe."""
    runs, experts = load_results(docs) if docs.is_dir() else ({}, {})
    pending = [f"- `{_label(r)}`: `{command} --runs {_label(r)}`" for r in declared if tuple(r) not in runs]
    tables = {f"test-set{suffix}": test_table(runs, experts, data.TEST_TASKS, data.PAPER_GROUPS),
              f"test-pending{suffix}": pending or ["None: every test run has a result."]}
    if beside is not None:
        first = load_results(beside)[0] if beside.is_dir() else {}
        seeds = (min((r[2] for r in first), default=0), declared[0][2])
        tables[f"test-seeds{suffix}"] = seeds_table(first, runs, seeds, data.TEST_TASKS, data.PAPER_GROUPS)
    if against is not None:
        first = load_results(against)[0] if against.is_dir() else {}
        tables[f"test-against{suffix}"] = recipe_table(first, runs, suffix.lstrip("-"), data.TEST_TASKS, base)
    return _rewrite(report, tables)


def _rewrite(report: Path, tables: dict[str, list[str]]) -> Path:
    text = report.read_text() if report.exists() else "# Results\n"
    for name, lines in tables.items():
        text = fill(text, name, lines, report)
    report.parent.mkdir(parents=True, exist_ok=True)
    tmp = report.with_name(report.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, report)
    return report


def build(report: Path, docs: Path, declared: list, command: str = "fp-bench results", suffix: str = "",
          against: Path | None = None, groups: dict[str, str] | None = None, base: str = "the test recipe") -> Path:
    """Rewrites the tables of `report` from <docs>/*.json, <docs>/probes/*.json and <docs>/precision/*.json (fp-eval
    --backend summaries, TASK__BACKEND.json); `declared`: the matrix's
    (task, method, seed) runs, those without a JSON listed as pending with the `command` that runs them;
    `against`: the records of the matrix these (a later recipe's) are set against in the table dev-against<suffix>,
    by the `groups` of their tasks (task -> difficulty group); `base`: what the table calls its recipe."""
    runs, experts = load_results(docs)
    tasks = list(dict.fromkeys([r[0] for r in declared] + [k[0] for k in runs]))
    pending = [f"- `{_label(r)}`: `{command} --runs {_label(r)}`" for r in declared if tuple(r) not in runs]
    tables = {"summary": summary_table(runs, experts, tasks), "protocol-figure": top5_table(runs, tasks),
              "probes": probe_table(load_probes(docs / "probes")), "runs": runs_table(runs, experts, tasks),
              "pending": pending or ["None: every declared run has a result."],
              "commands": commands(runs, experts), "low-precision": precision_table(load_precision(docs / "precision"))}
    if against is not None:
        first = load_results(against)[0] if against.is_dir() else {}
        mine = {t: g for t, g in (groups or {}).items() if t in tasks}
        tables[f"dev-against{suffix}"] = recipe_table(first, runs, suffix.lstrip("-"), mine, base)
    return _rewrite(report, tables)
