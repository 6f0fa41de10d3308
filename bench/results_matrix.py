"""The declared run matrix of `fp-bench results`: which (task, method, training seed) runs make up the
results table, the settings they share, where their files live, and the exact commands of each stage.

A run's stages, each skipped when its output already exists (so the matrix resumes after an interruption,
on another day or another machine):
    collect  fp-collect  -> <work>/data/<task>.zarr          (demos + 1 held-out episode, shared by all runs)
    train    fp-train    -> <work>/<task>/<method>-s<seed>.pt (resumes from its .state file)
    eval     fp-eval     -> <work>/<task>/<method>-s<seed>.eval.json
    record               -> <docs>/<task>__<method>__s<seed>.json (the committed result)
and once per task the scripted expert on the same evaluation episodes -> <docs>/<task>__expert.json.
"""
from __future__ import annotations

import shlex
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from flowpolicy.policy.config import ConsistencyConfig

TASKS = ("door-open", "assembly", "button-press-wall", "drawer-open", "hammer")
METHODS = ("flowpolicy", "ddim")

# The declared split, by the paper's Metaworld difficulty groups (DP3's grouping). Settings are chosen only on
# development tasks (their validation layouts, `fp-bench probe`); test tasks run with the declared settings
# and are never probed, so their table measures how the recipe carries over to tasks nobody tuned on.
# Every test task's scripted expert succeeded on 5/5 demo layouts before the split was declared.
DEV_TASKS: dict[str, str] = {
    "door-open": "easy", "button-press-wall": "easy", "drawer-open": "easy", "hammer": "medium",
    "assembly": "hard", "pick-place-wall": "very hard",
}
TEST_TASKS: dict[str, str] = {
    "coffee-button": "easy", "dial-turn": "easy", "window-open": "easy",
    "basketball": "medium", "peg-insert-side": "medium", "sweep-into": "medium",
    "pick-place": "hard", "push": "hard",
    "shelf-place": "very hard", "stick-pull": "very hard",
}


# The optimizer settings of the matrix, chosen on held-out action MSE only (the demo episode held out of
# training, never the evaluation episodes): in 500-step probes on drawer-open (167 warm-up steps), lr 1e-3
# instead of the reference's 1e-4 cut the held-out MSE of FlowPolicy from 0.090 to 0.036 (5e-4: 0.044) and
# of DDIM from 0.011 to 0.006. The reference's lr 1e-4 with 500 warm-up steps is made for ~45k steps; this
# CPU budget is 1-2k. Success on the validation layouts later showed this choice wrong on table-kept clouds
# (ARCHIVES below); the matrix keeps it so that each matrix differs from the one before it in one setting, the
# one its probes were made at: the crop (hammer, crop5mm), then delta_t (hammer and drawer-open, dt0.25),
# then the step budget.
LR = 1e-3
WARMUP = 200

# FlowPolicy's consistency time gap (r = min(t + delta_t, 1)). Only pairs whose r reaches 1 are tied to the
# data itself (f_r = x_1); with the reference's 1e-2 that is 1% of the samples, and the rest of the second
# segment, then the first, learn it by consistency propagated back in ~50 hops of 0.01, slowly at this budget.
# Chosen on the validation layouts (`fp-bench probe`, table-free clouds, the matrix's other settings, training
# seed 0, 40 episodes): hammer 0.01 -> 40%, 0.25 -> 65%, 0.5 -> 22.5% (the whole second segment is then plain
# regression, but the first segment learns only from the second's extrapolated predictions);
# drawer-open 0.01 -> 52.5%, 0.25 -> 85%. Probed after the matrix ran: 0.1 -> hammer 35%, drawer-open 70%
# (hammer's 0.01 > 0.1 says a single training seed is noisy). DDIM has no consistency pairs and ignores it.
DELTA_T = 0.25


# The step budget. At 1000 steps (the archived matrix) assembly was budget-bound for both methods and
# FlowPolicy's held-out MSE was still falling in every run; 2000 steps lifted both methods (FINDINGS). The
# ~20-minute cap is per run, so each run trains alone on both cores (2 torch threads) instead of side by side
# on one core each (26-27 min for the 2000-step assembly probes): 2000 steps take 11.8-17.1 min on a 2-core
# machine with AMX (x86 6-167-1), 16-23 min per run with its rollouts and evaluation, but about twice that on
# a 2-core Skylake-SP (6-85-4: 33-37 min), over the cap there (the report's Machine section gives each
# machine's speed). eval_every doubled with the budget, keeping 8 evaluation points (80 rollout episodes).
STEPS = 2000


@dataclass(frozen=True)
class Settings:
    """What every run of one matrix shares: the same data, network, budget and evaluation episodes."""
    preset: str = "cpu-small"
    steps: int = STEPS
    batch_size: int = 64
    n_points: int = 512
    demos: int = 10                  # training demos; one more episode is collected and held out (learning curve)
    demo_seed: int = 0
    eval_seeds: tuple[int, ...] = (0, 1, 2)
    episodes: int = 20               # per evaluation seed
    max_steps: int | None = None     # episode length (None: the task family's, 200 for Metaworld)
    eval_every: int = 250            # held-out action-MSE points of the learning curve (and rollouts): 8 per run
    threads: int = 2                 # each run trains alone on both cores (STEPS)
    lr: float = LR
    warmup: int = WARMUP
    rollout_episodes: int = 10       # simulator episodes at each eval point (the paper's top-5 figure); 0: none
    delta_t: float = DELTA_T         # FlowPolicy's consistency time gap (DDIM ignores it)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "n_points", "demos", "episodes", "eval_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0 or self.rollout_episodes < 0 or self.warmup < 0:
            raise ValueError(f"lr must be > 0, warmup and rollout_episodes >= 0; got {self.lr}, {self.warmup}, "
                             f"{self.rollout_episodes}")
        if not self.eval_seeds:
            raise ValueError("eval_seeds must not be empty")
        ConsistencyConfig(delta_t=self.delta_t)   # the policy's own check of the range

    def to_dict(self) -> dict:
        d = asdict(self)
        d["eval_seeds"] = list(self.eval_seeds)
        return d


@dataclass(frozen=True)
class Run:
    task: str
    method: str
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.seed < 0:
            raise ValueError(f"training seed must be >= 0, got {self.seed}")

    @property
    def key(self) -> str:
        return f"{self.task}__{self.method}__s{self.seed}"

    @property
    def label(self) -> str:
        return f"{self.task}/{self.method}/s{self.seed}"


# The declared matrix: every task with both methods at training seed 0, and door-open repeated with seeds
# 1 and 2 for a mean +- std over training seeds. Order = priority: a session that runs out of time leaves
# the tail pending and a later `fp-bench results` picks it up.
DECLARED: tuple[Run, ...] = (
    Run("door-open", "flowpolicy", 0), Run("door-open", "ddim", 0),
    *(Run(t, m, 0) for t in TASKS[1:] for m in METHODS),
    Run("door-open", "flowpolicy", 1), Run("door-open", "flowpolicy", 2),
    Run("door-open", "ddim", 1), Run("door-open", "ddim", 2),
    # A second training seed where one seed leaves the two methods' gap in doubt (hammer's validation probes
    # at delta_t 0.25 moved from 65% to 92.5% between training seeds 0 and 1).
    *(Run(t, m, 1) for t in ("hammer", "drawer-open", "assembly") for m in METHODS),
    # A third seed there: at 1000 steps the second moved single runs by up to 28 points (hammer FlowPolicy
    # 53.3 -> 81.7).
    *(Run(t, m, 2) for t in ("hammer", "drawer-open", "assembly") for m in METHODS),
)

# Shipped checkpoints: run -> path under the repository root (EMA weights only, <= 20 MB). Door-open
# FlowPolicy scored 60/60 at training seeds 0 and 1 and 58/60 at seed 2; seed 1 is shipped.
SHIPPED: dict[Run, str] = {Run("door-open", "flowpolicy", 1): "checkpoints/door-open.pt"}


# What the 1000-step matrix (archived below) showed beyond its numbers, written after its runs when it was the
# declared matrix; printed under its summary.
STEPS1000_FINDINGS: tuple[str, ...] = (
    "Training FlowPolicy's consistency pairs 0.25 apart in time instead of the reference's 0.01, the one change "
    "against the delta_t 0.01 matrix (below), raised its mean success at training seed 0 from 59.4% to 72.7% "
    "(assembly 16.7 -> 35.0, drawer-open 55.0 -> 80.0, hammer 31.7 -> 53.3, button-press-wall 96.7 -> 98.3, "
    "door-open 97.2 -> 96.7 over three training seeds), as the validation probes that chose it had shown (hammer "
    "40 -> 65, drawer-open 52.5 -> 85). With r = min(t + delta_t, 1), only the pairs whose r reaches 1 are tied to "
    "the data itself: 1% of them at 0.01, a quarter at 0.25, and consistency then has a few hops per segment to "
    "carry it back instead of ~50. FlowPolicy's held-out action MSE fell 1.6-2.1x on every task; it is 1.5-3.4x "
    "DDIM's (it was 2.3-4.7x).",
    "Training seeds 1 and 2 on hammer, drawer-open and assembly moved single runs by up to 32 points against "
    "seed 0 (hammer FlowPolicy 53.3 / 81.7 / 85.0 over seeds 0 / 1 / 2, DDIM 70.0 / 88.3 / 86.7; drawer-open "
    "FlowPolicy 80.0 / 100 / 100), so gaps under ~15 points on one seed are within training-seed noise. Over the "
    "three seeds DDIM-10 leads on drawer-open (99.4 vs 93.3) and hammer (81.7 vs 73.3), FlowPolicy on assembly "
    "(42.2 vs 37.2), and the two are level on door-open and button-press-wall; seed 0 carries the gap: over "
    "seeds 1 and 2 of those three tasks FlowPolicy averages 76.4% and DDIM 75.6% (the code of the seed-2 runs "
    "repeated seed 0's hammer FlowPolicy run bit for bit to step 125, so that is the seed, not a change of code; "
    "the point encoder's max pooling, changed after the matrix for a faster backward, moves that step's loss by "
    "rounding only, 0.0315261 -> 0.0315256). Assembly stays "
    "the weakest task for both (the expert: 100%); FlowPolicy's in-training rollouts there climbed from 0 at step 250 to "
    "their best, 0.6-0.7, at steps 875-1000 in seeds 0 and 1, and over the last 250 steps FlowPolicy's held-out "
    "action MSE fell 1.14-1.62x in every run (median 1.31x; DDIM's 0.94-2.02x, median 1.15x), so a longer budget "
    "may lift it. FlowPolicy answers in 6.8-11.2 ms per call against DDIM's 32-60 ms (p50, 1 thread, on a "
    "shared machine).",
    "Assembly is budget-bound for both methods: at twice the budget (2000 steps, otherwise the matrix's "
    "settings; validation layouts, training seed 0; 26-27 min per run here, over the ~20-minute cap) both reached "
    "72.5%, against 35.0% (FlowPolicy) and 25.0% (DDIM) at 1000 steps on the same episodes; FlowPolicy's "
    "held-out action MSE went on falling to step 2000 (0.0066 at 1000 -> 0.0035), DDIM's levelled off after "
    "step 1250 (0.0019-0.0023).",
    "Three FlowPolicy changes probed on the validation layouts after the matrix (training seed 0 unless said, "
    "delta_t 0.25) were not taken: a network that outputs the clean action chunk, the velocity derived from it "
    "(`fp-train --prediction sample`), halved the held-out action MSE and reached 100% on drawer-open (velocity: "
    "85%) but 40% / 57.5% on hammer over training seeds 0 / 1 (velocity: 65% / 92.5%); one consistency segment "
    "instead of the paper's two did worse on both (hammer 32.5%, drawer-open 62.5%); and consistency pairs kept "
    "inside their time segment, meeting its end point there as the paper's text has it (`fp-train --pair-limit "
    "segment`), did worse on every point (hammer 50% / 87.5% over seeds 0 / 1, drawer-open 75%).",
)


@dataclass(frozen=True)
class Archive:
    """An earlier matrix kept for comparison: its records in <docs>/<folder>/, shown below the current one."""
    title: str
    about: str                      # what differed from the matrix above it, and what it showed
    findings: tuple[str, ...] = ()


# Earlier matrices, newest first: folder under the docs folder -> Archive. Each differs from the one above it
# (the first from the declared matrix) in the setting its about text names; the report compares the two.
ARCHIVES: dict[str, Archive] = {
    "steps1000": Archive("the 1000-step budget", (
        "1000 optimizer steps instead of 2000, evaluated every 125 steps, the runs trained side by side on the 2 "
        "cores with one torch thread each (`threads` 1); otherwise the same demos, network, learning-rate "
        "schedule, delta_t 0.25 and evaluation episodes as the matrix above (the expert rows are the same runs). "
        "Its door-open FlowPolicy seed-0 checkpoint was the shipped one until the matrix above replaced it."),
        STEPS1000_FINDINGS),
    "dt0.01": Archive("FlowPolicy at the reference's delta_t 0.01", (
        "The same data (table-free clouds), network, budget and evaluation episodes as the matrix above, with "
        "FlowPolicy trained at the reference's consistency time gap, delta_t 0.01; its DDIM and expert rows are "
        "the same runs as above (copies). What it showed: dropping the table plane from the clouds (against the "
        "table-kept matrix below) raised the mean success of FlowPolicy from 49.8% to 59.4% and of DDIM from 50.4% "
        "to 80.0%; DDIM-10 then led on assembly, drawer-open and hammer (33.3 / 98.3 / 70.0 against 16.7 / 55.0 / "
        "31.7), FlowPolicy's held-out action MSE was 2.3-4.7x DDIM's on every task and its in-training rollouts "
        "trailed DDIM's from the first evaluation points. Its checkpoints were trained before delta_t was a "
        "matrix setting: their recorded fp-train commands carry no `--delta-t` (fp-train's default, 0.01).")),
    "table-kept": Archive("the table plane kept in the clouds", (
        "The same settings, data seeds, network, budget and evaluation episodes as the delta_t 0.01 matrix above, "
        "but the datasets were collected with the crop's floor at z = -0.01, below the table top, so that 55-65% of the "
        "512 sampled points lay on the table plane. What it showed: its lr 1e-3 had been chosen on held-out "
        "action MSE and was wrong for success (on the validation layouts lr 1e-4 for 1500 steps did better on "
        "door-open and drawer-open for both methods); training seeds moved a validation probe by up to 37 "
        "points (drawer-open FlowPolicy 62.5 -> 100), more than delta_t 0.1 / 0.25 or the stop-gradient target "
        "did; both methods failed assembly and hammer; FlowPolicy's drawer-open failures sat at the ends of the "
        "drawer's position range, on the demo layouts too. Its recorded fp-collect commands (and those of the "
        "probes marked \"table in cloud\") predate the crop change: they reproduce its data with "
        "`--crop=-0.6,0.6,0.3,1.0,-0.01,0.6` added.")),
    "lr1e-4": Archive("the reference learning rate (lr 1e-4)", (
        "lr 1e-4 with 500 warm-up steps, 1500 steps, eval every 250, no in-training "
        "rollouts; otherwise the same data as the table-kept matrix (the table plane in the clouds; the same "
        "`--crop` reproduces it), network, "
        "batch and evaluation episodes. Its recorded episodes showed "
        "the failures: on assembly FlowPolicy grasped and lifted the ring, then carried it past the peg; on hammer "
        "the gripper went to the handle and on towards the nail box without picking the hammer up; hammer "
        "FlowPolicy with twice the budget (3000 steps, `docs/results/diagnostics/`) reached 5.0%. Its door-open DDIM "
        "run started with a 3000-step budget and was resumed after its step-500 checkpoint with --steps 1500.")),
}


@dataclass(frozen=True)
class NextMatrix:
    """A matrix run beside the declared one, in its own folders, so that the declared table stays whole until
    the new one has every row (then it becomes the declared matrix and the old one an archive)."""
    folder: str                     # its result JSONs: <docs>/<folder>/
    work: str
    report: str                     # its own report (not committed; the declared report shows a summary)
    overrides: dict                 # its settings: the declared matrix's with these changed
    title: str
    about: str

    def settings(self) -> Settings:
        return replace(Settings(), **self.overrides)

    def layout(self, docs: Path) -> Layout:
        return Layout(Path(self.work), docs / self.folder, Path(self.report))


# No next matrix is in progress. To run one beside the declared matrix (its own folders and settings, so
# the declared table stays whole until the new one has every row), set NEXT to a NextMatrix, e.g.
#   NextMatrix(folder="steps4000", work="runs/results-4000", report="runs/results-4000/RESULTS.md",
#              overrides={"steps": 4000, "eval_every": 500}, title="...", about="...")
NEXT: NextMatrix | None = None

# What the declared matrix showed beyond its numbers, written after its runs; printed under "Against the goal".
FINDINGS: tuple[str, ...] = (
    "Twice the step budget, the one change against the 1000-step matrix (below), raised the mean success over "
    "the five tasks, over the training seeds both matrices ran, from 80.8% to 91.8% for FlowPolicy and from 83.3% "
    "to 92.8% for DDIM-10; most on assembly (FlowPolicy 42.2 -> 73.9, DDIM 37.2 -> 80.0, three seeds each) and "
    "on FlowPolicy's hammer (73.3 -> 86.1; DDIM 81.7 -> 83.9) and drawer-open (93.3 -> 100). Where "
    "FlowPolicy trailed DDIM at 1000 steps (drawer-open, hammer), it is now level or ahead.",
    "FlowPolicy reaches the 90% goal (91.8% over the five tasks) but DDIM is 1.0 point ahead (92.8%): FlowPolicy "
    "is at or above DDIM on button-press-wall, drawer-open and hammer (86.1 vs 83.9), 2 episodes in 180 behind "
    "on door-open (98.9 vs 100) and behind on assembly (73.9 vs 80.0). Training seeds move hammer and drawer-open "
    "less than at 1000 steps (spread over three seeds: hammer FlowPolicy 8.3 points, DDIM 5.0; at 1000 steps "
    "31.7 and 18.3), but assembly by up to 31.7 (FlowPolicy 81.7 / 56.7 / 83.3, DDIM 81.7 / 63.3 / 95.0 over "
    "seeds 0 / 1 / 2), so the assembly gap, and with it the 1-point gap of the means, is within training-seed "
    "noise.",
    "Assembly stays the weakest task for both (the expert: 100%). FlowPolicy's held-out action MSE there halved "
    "between steps 1000 and 2000 in all three runs (2.03-2.14x), DDIM's moved 0.95-1.72x, so FlowPolicy is still "
    "budget-bound on it; a longer budget does not fit the ~20-minute cap of these 2-core CPUs.",
    "FlowPolicy answers in 5.9-9.1 ms per call against DDIM's 33.2-44.3 ms on the AMX machine (p50, batch 1, 1 "
    "thread; medians 7.7 and 37.3 ms, 4.8x) at the same success; the Every run table has each run's figure. "
    "Trained alone on both cores, 2000 steps took 11.8-15.1 min per run there and 32.6-36.6 min on the Skylake-SP "
    "(3 runs), over the ~20-minute cap.",
)

# What happened to a run that its JSON does not say; printed under the table.
NOTES: dict[Run, str] = {}


def parse_run(text: str) -> Run:
    """"door-open/flowpolicy/s0" or "door-open/ddim/1" or "door-open/ddim" (seed 0) -> Run."""
    parts = text.strip().split("/")
    if len(parts) not in (2, 3) or not all(parts):
        raise ValueError(f"bad run {text!r}: use TASK/METHOD[/sSEED], e.g. door-open/flowpolicy/s0")
    seed = 0
    if len(parts) == 3:
        s = parts[2][1:] if parts[2].startswith("s") else parts[2]
        if not s.isdigit():
            raise ValueError(f"bad run {text!r}: the seed must be an integer, e.g. s0")
        seed = int(s)
    return Run(parts[0], parts[1], seed)


@dataclass(frozen=True)
class Layout:
    """Where a matrix keeps its files: `work` (large, not committed) and `docs` (the committed JSONs)."""
    work: Path
    docs: Path
    report: Path
    extra: dict = field(default_factory=dict)

    def dataset(self, task: str) -> Path:
        return self.work / "data" / f"{task}.zarr"

    def ckpt(self, run: Run) -> Path:
        return self.work / run.task / f"{run.method}-s{run.seed}.pt"

    def eval_json(self, run: Run) -> Path:
        return self.work / run.task / f"{run.method}-s{run.seed}.eval.json"

    def per_call_eval_json(self, run: Run) -> Path:
        return self.work / run.task / f"{run.method}-s{run.seed}.eval-per-call.json"

    def expert_eval_json(self, task: str, seed: int) -> Path:
        return self.work / task / f"expert-seed{seed}.eval.json"

    def result(self, run: Run) -> Path:
        return self.docs / f"{run.key}.json"

    def expert_result(self, task: str) -> Path:
        return self.docs / f"{task}__expert.json"


def collect_argv(task: str, s: Settings, lay: Layout) -> list[str]:
    argv = ["--task", task, "--episodes", str(s.demos + 1), "--out", str(lay.dataset(task)),
            "--seed", str(s.demo_seed), "--n-points", str(s.n_points), "--no-progress"]
    return argv + (["--max-steps", str(s.max_steps)] if s.max_steps else [])


def train_argv(run: Run, s: Settings, lay: Layout) -> list[str]:
    # --val-episodes 1: the last collected episode is held out, so exactly `demos` episodes are trained on.
    return ["--data", str(lay.dataset(run.task)), "--out", str(lay.ckpt(run)), "--preset", s.preset,
            "--method", run.method, "--steps", str(s.steps), "--batch-size", str(s.batch_size),
            "--seed", str(run.seed), "--n-points", str(s.n_points), "--val-episodes", "1",
            "--eval-every", str(s.eval_every), "--threads", str(s.threads), "--lr", f"{s.lr:g}",
            "--warmup", str(s.warmup), "--no-progress",
            "--resume", *rollout_argv(s), *(["--delta-t", f"{s.delta_t:g}"] if run.method == "flowpolicy" else [])]


def rollout_argv(s: Settings) -> list[str]:
    """In-training rollouts: env seed 0 of the evaluation stream, so every run is scored on the same layouts."""
    if not s.rollout_episodes:
        return []
    return ["--rollout-episodes", str(s.rollout_episodes)] + (["--rollout-max-steps", str(s.max_steps)] if s.max_steps else [])


def eval_argv(run: Run, s: Settings, lay: Layout) -> list[str]:
    argv = ["--ckpt", str(lay.ckpt(run)), "--task", run.task, "--episodes", str(s.episodes),
            "--seeds", ",".join(map(str, s.eval_seeds)), "--json", str(lay.eval_json(run)), "--no-progress"]
    return argv + (["--max-steps", str(s.max_steps)] if s.max_steps else [])


def per_call_eval_argv(run: Run, s: Settings, lay: Layout, ckpt: Path) -> list[str]:
    """The same episodes with one history frame per call, as a policy server sees them (sim_worker),
    on `ckpt` (the shipped file)."""
    argv = eval_argv(run, s, lay)
    argv[argv.index("--ckpt") + 1] = str(ckpt)
    argv[argv.index("--json") + 1] = str(lay.per_call_eval_json(run))
    return argv + ["--history", "per-call"]


def expert_argv(task: str, seed: int, s: Settings, lay: Layout) -> list[str]:
    argv = ["--tasks", task, "--episodes", str(s.episodes), "--seed", str(seed),
            "--json", str(lay.expert_eval_json(task, seed))]
    return argv + (["--max-steps", str(s.max_steps)] if s.max_steps else [])


def shell(prog: str, argv: list[str]) -> str:
    """The command line a user would type for one stage."""
    return " ".join(shlex.quote(x) for x in [*prog.split(), *argv])


def with_overrides(s: Settings, **kw) -> Settings:
    return replace(s, **{k: v for k, v in kw.items() if v is not None})
