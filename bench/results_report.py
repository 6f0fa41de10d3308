"""Rebuilds docs/RESULTS.md and its learning-curve PNG from the committed result JSONs alone.

Rows: one per finished (task, method, training seed) run; success is the mean +- std of the per-seed
success rates over the evaluation seeds (20 episodes each), from the fixed final EMA checkpoint. Runs of
the declared matrix without a JSON are listed as pending, with the command that runs them.
"""
from __future__ import annotations

import json
import os
from dataclasses import fields
from pathlib import Path

from flowpolicy.policy.config import ConsistencyConfig
from flowpolicy.sim_worker.tasks import keeps_table

from .probe import load_probes, probe_lines
from .results_matrix import ARCHIVES, DECLARED, FINDINGS, NEXT, NOTES, Layout, Run, Settings
from .results_stages import SPEED_FLAGS

METHOD_NAMES = {"flowpolicy": "FlowPolicy (one-step)", "ddim": "DDIM baseline", "expert": "scripted expert"}


def load_results(docs: Path) -> tuple[dict[Run, dict], dict[str, dict]]:
    runs, experts = {}, {}
    for path in sorted(docs.glob("*.json")):
        rec = json.loads(path.read_text())
        if rec.get("method") == "expert":
            experts[rec["task"]] = rec
        elif rec.get("method") in ("flowpolicy", "ddim"):
            runs[Run(rec["task"], rec["method"], rec["train_seed"])] = rec
    return runs, experts


def _pct(mean: float, std: float) -> str:
    return f"{100 * mean:.1f} +- {100 * std:.1f}"


def _seeds(rec: dict) -> str:
    return " / ".join(f"{100 * v:.0f}" for v in rec["success_per_seed"].values())


# One colour per method and training seed, the same in every panel.
_CURVE_COLORS = {"flowpolicy": ("tab:red", "tab:orange", "tab:brown"), "ddim": ("tab:blue", "tab:cyan", "tab:purple")}


def plot(results: dict[Run, dict], path: Path) -> bool:
    """Per task: held-out action MSE of the EMA policy vs training step, one line per run, and below it the
    in-training rollout success where the runs recorded one; False if no run has a history."""
    curves = [(r, rec["history"]) for r, rec in results.items() if any("val_mse" in h for h in rec.get("history", []))]
    if not curves:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r.task for r, _ in curves})
    rows = [("val_mse", "held-out action MSE (EMA policy)")]
    if any("success" in h for _, hist in curves for h in hist):
        rows.append(("success", "in-training rollout success"))
    fig, axes = plt.subplots(len(rows), len(tasks), figsize=(4.2 * len(tasks), 3.4 * len(rows)), squeeze=False)
    for row, (key, ylabel) in enumerate(rows):
        for ax, task in zip(axes[row], tasks):
            for r, hist in sorted((c for c in curves if c[0].task == task), key=lambda c: (c[0].method, c[0].seed)):
                pts = [(h["step"], h[key]) for h in hist if h.get(key) is not None]
                if pts:
                    ax.plot(*zip(*pts), label=f"{r.method} s{r.seed}", color=_CURVE_COLORS[r.method][r.seed % 3],
                            linestyle="-" if r.method == "flowpolicy" else "--", marker="." if key == "success" else None)
            if key == "val_mse":
                ax.set_yscale("log")
                ax.set_title(task)
            else:
                ax.set_ylim(-0.05, 1.05)
            ax.set_xlabel("training step")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        axes[row][0].set_ylabel(ylabel)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _final_mse(rec: dict) -> str:
    """The last held-out action MSE of a run's learning curve ('-' when it has none)."""
    vals = [h["val_mse"] for h in rec.get("history", []) if "val_mse" in h]
    return f"{vals[-1]:.4f}" if vals else "-"


def _runs_of(results: dict[Run, dict], task: str, method: str) -> list[dict]:
    """The records of one (task, method), over its training seeds."""
    return [rec for r, rec in results.items() if (r.task, r.method) == (task, method)]


def _top5(rec: dict) -> str:
    return "-" if rec.get("protocol_top5") is None else f"{100 * rec['protocol_top5']:.1f}"


def _crop_clause(results: dict[Run, dict]) -> str:
    """The workspace crop the runs' datasets were collected with, when they all share one."""
    crops = {tuple(rec["crop"]) if rec.get("crop") else None for rec in results.values()}
    if len(crops) != 1 or None in crops:
        return ""
    crop = crops.pop()
    x0, x1, y0, y1, z0, z1 = crop
    return (f", cropped to the world-frame box x ({x0:g}, {x1:g}), y ({y0:g}, {y1:g}), z ({z0:g}, {z1:g}) m: the table "
            f"plane (z = 0) {'kept' if keeps_table(crop) else 'dropped'}")


def _span(values: list[float], digits: int) -> str:
    """The span of these figures as "lo-hi", or one figure when they round alike; "" when there are none."""
    if not values:
        return ""
    lo, hi = f"{min(values):.{digits}f}", f"{max(values):.{digits}f}"
    return lo if lo == hi else f"{lo}-{hi}"


def _rate_range(recs) -> str:
    """The training speeds (steps/s) of these records; "" when none was recorded."""
    return _span([rec["steps"] / rec["train_seconds"] for rec in recs if rec.get("train_seconds")], 2)


def _minutes_range(recs) -> str:
    """The training minutes per run of these records; "" when none was recorded."""
    return _span([rec["train_seconds"] / 60 for rec in recs if rec.get("train_seconds")], 1)


def _speed_clause(results: dict[Run, dict], s: Settings) -> str:
    """The training speed the records show (one-thread runs shared the machine, so their range is wide)."""
    rates = _rate_range(results.values())
    if not rates:
        return ""
    how = "two or more side by side on the 2 cores" if s.threads == 1 else "one at a time"
    return f": the runs below trained at {rates} steps/s, {how}"


def _machine_key(rec: dict) -> str:
    """Records with the same key ran on the same kind of machine (name, x86 model, speed flags)."""
    m = rec["machine"]
    return json.dumps([m.get("cpu"), m.get("cpu_id"), m.get("cpu_flags")])


def _machine_lines(results: dict[Run, dict]) -> list[str]:
    """One line per kind of machine the records ran on, with its runs' training speed."""
    machines: dict[str, list[dict]] = {}
    for rec in results.values():
        machines.setdefault(_machine_key(rec), []).append(rec)
    lines = []
    for recs in machines.values():
        m = recs[0]["machine"]
        if m.get("cpu_id"):
            lacks = [f for f in SPEED_FLAGS if f not in m["cpu_flags"]]
            ident = (f" (x86 family-model-stepping {m['cpu_id']}; {', '.join(m['cpu_flags']) or 'none'}"
                     + (f"; no {', '.join(lacks)}" if lacks else "") + ")")
        else:
            ident = " (CPU model and flags not recorded)"
        rates = _rate_range(recs)
        speed = f", training at {rates} steps/s ({_minutes_range(recs)} min per run)" if rates else ""
        lines.append(f"- {m['cpu']}{ident}, {m['cores']} cores, {m['os']}, Python {m['python']}, torch {m['torch']}, "
                     f"GPU: {m['gpu'] or 'none'}: {len(recs)} run(s){speed}. The machine was shared with other jobs "
                     "while these runs trained and evaluated, so training times and latencies are upper bounds of "
                     "what it does idle.")
    return lines


def _summary_lines(results: dict[Run, dict], experts: dict[str, dict], tasks: list[str]) -> list[str]:
    """Per task: each method's mean over its finished training seeds, beside the expert."""
    import numpy as np
    lines = ["| task | FlowPolicy (NFE 1) | DDIM (NFE 10) | scripted expert |", "|---|---|---|---|"]
    means: dict[str, list[float]] = {"flowpolicy": [], "ddim": []}
    for task in tasks:
        cells = []
        for method in ("flowpolicy", "ddim"):
            vals = [rec["success_mean"] for rec in _runs_of(results, task, method)]
            if not vals:
                cells.append("pending")
                continue
            if len(vals) > 1:
                cells.append(f"{100 * np.mean(vals):.1f} +- {100 * np.std(vals):.1f} ({len(vals)} training seeds)")
            else:
                cells.append(f"{100 * vals[0]:.1f}")
            means[method].append(float(np.mean(vals)))
        ex = experts.get(task)
        cells.append(f"{100 * ex['success_mean']:.1f}" if ex else "pending")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    for method in ("flowpolicy", "ddim"):
        if means[method]:
            n = len(means[method])
            lines.append(f"\nMean success of {METHOD_NAMES[method]} over the {n} finished task(s): "
                         f"**{100 * np.mean(means[method]):.1f}%**" + ("" if n == len(tasks) else
                                                                         f" ({len(tasks) - n} task(s) pending)"))
    return lines


def _protocol_lines(results: dict[Run, dict], tasks: list[str]) -> list[str]:
    """Per task and method: the paper's top-5 in-training figure beside the fixed final-checkpoint one."""
    import numpy as np
    if not any(rec.get("protocol_top5") is not None for rec in results.values()):
        return []
    lines = ["| task | FlowPolicy top-5 (fixed) | DDIM top-5 (fixed) |", "|---|---|---|"]
    for task in tasks:
        cells = []
        for method in ("flowpolicy", "ddim"):
            recs = [rec for rec in _runs_of(results, task, method) if rec.get("protocol_top5") is not None]
            cells.append(f"{100 * np.mean([r['protocol_top5'] for r in recs]):.1f} "
                         f"({100 * np.mean([r['success_mean'] for r in recs]):.1f})" if recs else "-")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines


def _versus_lines(current: dict[Run, dict], earlier: dict[Run, dict], tasks: list[str],
                  names: tuple[str, str] = ("this matrix", "earlier")) -> list[str]:
    """Per task and method: one matrix's success beside an earlier one's, and the change, over the training
    seeds both ran (a seed only one of them has would otherwise pass for a change of setting)."""
    import numpy as np

    def by_seed(results, task, method):
        return {r.seed: rec["success_mean"] for r, rec in results.items() if (r.task, r.method) == (task, method)}

    now_name, before_name = names
    lines = [f"| task | FlowPolicy: {now_name} / {before_name} | DDIM: {now_name} / {before_name} |", "|---|---|---|"]
    for task in tasks:
        cells = []
        for method in ("flowpolicy", "ddim"):
            now_s, before_s = by_seed(current, task, method), by_seed(earlier, task, method)
            seeds = now_s.keys() & before_s.keys()
            if not seeds:
                cells.append("-")
            else:
                now, before = (float(np.mean([d[k] for k in seeds])) for d in (now_s, before_s))
                cells.append(f"{100 * now:.1f} / {100 * before:.1f} ({100 * (now - before):+.1f})")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines


def _goal_lines(results: dict[Run, dict], tasks: list[str]) -> list[str]:
    """The goal (FlowPolicy >= 90% mean over the tasks and >= DDIM at equal budget), checked, shortfalls named."""
    import numpy as np
    lines = []
    by = {(t, m): [rec["success_mean"] for rec in _runs_of(results, t, m)] for t in tasks for m in ("flowpolicy", "ddim")}
    done = [t for t in tasks if by[(t, "flowpolicy")]]
    missing = [t for t in tasks if not by[(t, "flowpolicy")]]
    if done:
        fp = float(np.mean([np.mean(by[(t, "flowpolicy")]) for t in done]))
        verdict = "below" if fp < 0.9 else "at or above"
        lines.append(f"- FlowPolicy's mean success over the finished task(s) ({', '.join(done)}) is {100 * fp:.1f}%, "
                     f"{verdict} the 90% goal" + (f"; the goal is over five tasks and these are not run yet: "
                                                  f"{', '.join(missing)}." if missing else "."))
    else:
        lines.append("- No FlowPolicy run has finished yet.")
    for t in done:
        f = float(np.mean(by[(t, "flowpolicy")]))
        if by[(t, "ddim")]:
            d = float(np.mean(by[(t, "ddim")]))
            # equal successes averaged over different per-seed rates differ in the last bits (49/60 both)
            rel = "at least as high as" if f >= d - 1e-9 else "below"
            lines.append(f"- {t}: FlowPolicy {100 * f:.1f}% is {rel} the DDIM baseline's {100 * d:.1f}% at the same budget.")
        else:
            lines.append(f"- {t}: the DDIM baseline has not been run yet.")
        if f < 0.9:
            lines.append(f"- {t}: FlowPolicy falls short of 90% at this budget; nothing was tuned on the evaluation "
                         "episodes (the settings are declared in `bench/results_matrix.py`).")
    return lines


def _next_lines(lay: Layout, results: dict[Run, dict], tasks: list[str]) -> list[str]:
    """The next matrix (NEXT) in the declared report: what has finished, beside the declared runs."""
    if NEXT is None:
        return []
    nxt = NEXT.layout(lay.docs)
    runs, experts = load_results(nxt.docs)
    if not runs:
        return []
    done = sum(r in runs for r in DECLARED)
    intro = (f"{NEXT.about} {done} of its {len(DECLARED)} declared runs have finished; `fp-bench results --next` "
             f"runs the rest (resumable) and rebuilds this section. Its result JSONs are in "
             f"`{os.path.relpath(nxt.docs, lay.report.parent)}/`, their rows and commands in its own report "
             f"(`{nxt.report}`, rebuilt by the same command).")
    versus = ("The same tasks in both matrices (success %, fixed final checkpoint, mean over the training seeds both "
              f"ran; this matrix: {NEXT.settings().steps} steps, earlier: {Settings().steps}):")
    return ([f"## Next matrix: {NEXT.title}", "", intro, ""] + _summary_lines(runs, experts, tasks)
            + ["", "Against the goal, at this budget:", ""] + _goal_lines(runs, tasks)
            + ["", versus, ""] + _versus_lines(runs, results, tasks)
            + ["", "Its runs trained on:", ""] + _machine_lines(runs) + [""])


# docs/RESULTS.md is rebuilt whole from the result JSONs, except for the part people write between these
# markers (runs outside the matrix, such as the README's commands as printed), which each rebuild keeps.
HAND_WRITTEN = ("<!-- hand-written: kept by fp-bench results -->", "<!-- end of the hand-written part -->")


def hand_written(report: Path) -> list[str]:
    """The lines between the HAND_WRITTEN markers of an existing report, markers included ([] if none)."""
    text = report.read_text() if report.is_file() else ""
    start, end = (text.find(m) for m in HAND_WRITTEN)
    if start < 0 or end < start:
        return []
    return text[start:end + len(HAND_WRITTEN[1])].split("\n") + [""]


def build(lay: Layout, declared: list[Run], s: Settings, shipped: dict[Run, str] | None = None,
          command: str = "fp-bench results") -> Path:
    """Write lay.report from lay.docs' JSONs; `command` is what runs this matrix (pending runs are listed with it)."""
    results, experts = load_results(lay.docs)
    if results:                     # describe the protocol the records were made with, not today's defaults
        # records made before delta_t was a matrix setting trained with the reference's
        rec_s = {"delta_t": ConsistencyConfig.delta_t, **next(iter(results.values()))["settings"]}
        known = {f.name for f in fields(Settings)}
        s = Settings(**{k: (tuple(v) if k == "eval_seeds" else v) for k, v in rec_s.items() if k in known})
    png = lay.report.with_name("results_learning_curves.png")
    has_plot = plot(results, png)
    tasks = list(dict.fromkeys([r.task for r in declared] + [r.task for r in results]))
    out = ["# Results", "",
           "FlowPolicy (one consistency-flow step) against the DDIM baseline (10 denoising steps) on the same network, "
           "the same demonstrations and the same step budget, trained and evaluated on this CPU. "
           "Rebuilt by `fp-bench results` from `docs/results/*.json`.", "",
           "## Protocol", "",
           f"- Data: {s.demos} scripted-expert demos per task (`fp-collect`, demo layout stream, seed {s.demo_seed}), "
           f"plus one more episode held out for the learning curve only. {s.n_points} points per cloud"
           + _crop_clause(results) + ".",
           f"- Training: preset `{s.preset}`, {s.steps} optimizer steps, batch {s.batch_size}, AdamW at lr {s.lr:g} "
           f"(cosine schedule, {s.warmup} warm-up steps), EMA; the same network, data and budget for both methods, "
           f"{s.threads} torch thread{'s' if s.threads > 1 else ''} per run. "
           f"FlowPolicy's consistency pairs are delta_t {s.delta_t:g} apart in time (the reference's: "
           f"{ConsistencyConfig.delta_t:g}). "
           "The budget is sized for this 2-core CPU (at most ~20 min per run)" + _speed_clause(results, s) + "."
           + (" They trained on more than one machine; the Machine section gives each one's speed."
              if len({_machine_key(rec) for rec in results.values()}) > 1 else ""),
           f"- Evaluation: the fixed final EMA checkpoint (not the best of several) on {s.episodes} episodes for each of "
           f"the environment seeds {', '.join(map(str, s.eval_seeds))} ({s.episodes * len(s.eval_seeds)} episodes), "
           "evaluation layout stream (disjoint from the demo layouts); an episode succeeds when the env's success flag is "
           "set at any step. Success is given as mean +- std (ddof 0) of the per-seed rates, in percent. "
           "The scripted expert runs the same episodes.",
           "- Nothing was tuned on the evaluation episodes. " + (
               f"The paper's protocol figure is reported beside the fixed one, labelled: at every {s.eval_every}-step "
               f"evaluation point the EMA policy also ran {s.rollout_episodes} episodes of environment seed 0 "
               "(`fp-train --rollout-episodes`), and the figure is the mean of the 5 best of those in-training "
               "evaluations. It selects on evaluation episodes, so it is optimistic by construction; the fixed "
               "final-checkpoint figure is the headline." if s.rollout_episodes else
               "The paper's protocol figure (mean of the top-5 evaluations during training) was not computed for these "
               "runs: they were trained without in-training rollouts."),
           "- Inference ms: median wall time of one policy call (observation history -> action chunk) at batch 1 inside "
           "`fp-eval`, 1 torch thread, on the shared machine below.", ""]
    out += ["## Summary (success %, fixed final checkpoint)", ""] + _summary_lines(results, experts, tasks) + [""]
    proto = _protocol_lines(results, tasks)
    if proto:
        out += ["## The paper's protocol figure (top-5 of in-training evaluations; optimistic)", "",
                "Mean of the 5 best in-training evaluations, with the fixed final-checkpoint figure of the same runs "
                "in parentheses; success %.", ""] + proto + [""]
    out += ["## Against the goal", ""] + _goal_lines(results, tasks) + [""]
    if FINDINGS and results and all(rec["settings"] == Settings().to_dict() for rec in results.values()):
        out += ["## Findings", ""] + [f"- {f}" for f in FINDINGS] + [""]
    out += hand_written(lay.report)
    probes = load_probes(lay.docs / "probes")
    if probes:
        out += ["## Choosing settings on validation layouts", "",
                "`fp-bench probe` trains one setting on one task (the same demos) and scores it on episodes of the "
                "validation layout stream, disjoint from the demo and the evaluation layouts, so "
                "settings can be compared on success without looking at the episodes of the table above. Each row "
                f"is a JSON in `{os.path.relpath(lay.docs / 'probes', lay.report.parent)}/` with its exact commands.",
                ""] + probe_lines(probes) + [""]
    out += _next_lines(lay, results, tasks)
    above = results             # each archive is compared with the matrix above it: one change of setting apart
    for folder, archive in ARCHIVES.items():
        old_runs, old_experts = load_results(lay.docs / folder)
        if old_runs:
            out += [f"## Earlier matrix: {archive.title}", "", f"{archive.about} Its result JSONs are in "
                    f"`{os.path.relpath(lay.docs / folder, lay.report.parent)}/`.", ""]
            out += _summary_lines(old_runs, old_experts, tasks) + [""]
            out += ["The same tasks in the matrix above and in this one (success %, fixed final checkpoint, mean over "
                    "the training seeds both ran):",
                    ""] + _versus_lines(above, old_runs, tasks, ("above", "this one")) + [""]
            if archive.findings:
                out += ["What it showed beyond its numbers, written when it was the declared matrix:", ""]
                out += [f"- {f}" for f in archive.findings] + [""]
            above = old_runs
    out += ["## Every run", "",
            "| task | method | train seed | NFE | success % (mean +- std over env seeds) | per env seed | "
            "inference ms (p50) | training time | steps | held-out action MSE (last) | top-5 protocol % |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(results, key=lambda r: (tasks.index(r.task) if r.task in tasks else 99, r.method, r.seed)):
        rec = results[r]
        out.append(f"| {r.task} | {METHOD_NAMES[r.method]} | {r.seed} | {rec['nfe']} | "
                   f"{_pct(rec['success_mean'], rec['success_std'])} ({rec['successes']}/{rec['episodes']}) | "
                   f"{_seeds(rec)} | {rec['inference_ms']['p50']:.1f} | {rec['train_seconds'] / 60:.1f} min | {rec['steps']} | "
                   f"{_final_mse(rec)} | {_top5(rec)} |")
    for task in tasks:
        if task in experts:
            ex = experts[task]
            out.append(f"| {task} | scripted expert | - | - | {_pct(ex['success_mean'], ex['success_std'])} | {_seeds(ex)} | - | - | - | - | - |")
    # notes describe the declared matrix's runs: not a run made with other settings (e.g. a test's)
    notes = [f"- `{r.label}`: {NOTES[r]}." for r in results if r in NOTES and results[r]["settings"] == Settings().to_dict()]
    if notes:
        out += ["", "Notes:", ""] + notes
    pending = [r for r in declared if r not in results]
    out += ["", "## Pending runs", ""]
    if pending:
        out += [f"Declared in `bench/results_matrix.py` but not run yet; `{command}` runs them (resumable):", ""]
        out += [f"- `{r.label}`: `{command} --runs {r.label}`" for r in pending]
    else:
        out.append("None: every declared run has a result.")
    if has_plot:
        out += ["", "## Learning curves", "",
                f"![held-out action MSE vs training step]({os.path.relpath(png, lay.report.parent)})", "",
                "Top: action MSE of the EMA policy's samples on the held-out demo episode, every "
                f"{s.eval_every} steps (the consistency loss itself is ~1e-5 by construction and says little)."
                + (f" Bottom: success of the {s.rollout_episodes} in-training rollout episodes at the same points."
                   if s.rollout_episodes else "")]
    if shipped:
        out += ["", "## Shipped checkpoints", ""]
        for r, p in shipped.items():
            if r in results:
                rec = results[r]
                out.append(f"- `{p}`: run `{r.label}` (EMA weights; provenance, commands and evaluation inside the "
                           f"file's header; source sha256 `{rec['checkpoint']['sha256'][:16]}...`)")
                pc = rec.get("per_call")
                if pc:
                    out.append(f"  - served through `fp-serve` + `sim_worker`, the policy's history holds one frame per "
                               f"Act call instead of the consecutive frames it was trained on; the shipped file on the "
                               f"same {pc['episodes']} episodes that way (`fp-eval --history per-call`): "
                               f"{_pct(pc['success_mean'], pc['success_std'])} ({pc['successes']}/{pc['episodes']}) "
                               f"vs {_pct(rec['success_mean'], rec['success_std'])} with consecutive frames.")
    out += ["", "## Reproduce", "", "Everything above, resumably: `fp-bench results` (or `bench/results.sh`). "
            "Each row's own commands:", ""]
    for r in sorted(results, key=lambda r: (r.task, r.method, r.seed)):
        c = results[r]["commands"]
        out += [f"**{r.label}**", "```", c["collect"], c["train"], c["eval"], "```"]
    for task in sorted(experts):
        out += [f"**{task}/expert**", "```", *experts[task]["commands"]["eval"], "```"]
    if results:
        out += ["", "## Machine", ""] + _machine_lines(results)
    lay.report.parent.mkdir(parents=True, exist_ok=True)
    lay.report.write_text("\n".join(out) + "\n")
    return lay.report
