"""The declared run matrix of `fp-bench results`, as data: the development/test split, the settings every run
shares, the runs in priority order and the shipped checkpoints. bench/results.py runs it; why each setting has
its value is written in docs/training.md and docs/RESULTS.md.
"""

METHODS = ("flowpolicy", "ddim")

# The declared split, by the paper's Metaworld difficulty groups (DP3's grouping). Settings are chosen only on
# development tasks (their validation layouts, `fp-bench probe`); test tasks run with the declared settings and are
# never probed, so their table measures how the recipe carries over to tasks nobody tuned on.
DEV_TASKS = {
    "door-open": "easy", "button-press-wall": "easy", "drawer-open": "easy", "hammer": "medium",
    "assembly": "hard", "pick-place-wall": "very hard",
    "sweep": "medium",          # added 2026-12-22, before its first run, to probe the test set's medium shortfall
    "box-close": "medium",      # added 2026-12-22, before its first run: sweep did not show the shortfall
    "bin-picking": "medium",    # added 2026-12-22, before their first runs: box-close did not show it either
    "soccer": "medium",
    "hand-insert": "hard",      # added 2026-12-25, before their first runs, to look for the test set's gap between
    "pick-out-of-hole": "hard",  # the methods (DDIM-10 ahead on the medium group) on tasks outside it
}
TEST_TASKS = {
    "coffee-button": "easy", "dial-turn": "easy", "window-open": "easy",
    "basketball": "medium", "peg-insert-side": "medium", "sweep-into": "medium",
    "pick-place": "hard", "push": "hard",
    "shelf-place": "very hard", "stick-pull": "very hard",
}

# The paper's Table 2 per Metaworld group: (FlowPolicy, DP3), success %, mean of the top 5 in-training
# evaluations (a more optimistic protocol than the fixed final checkpoint), and the group's task count there.
PAPER_GROUPS = {"easy": (90.2, 87.3, 21), "medium": (47.5, 44.5, 4), "hard": (37.2, 32.7, 4), "very hard": (36.6, 39.4, 5)}

# What every run shares: the same data, network, budget and evaluation episodes (the field names of
# results.Settings and of the "settings" of each result JSON).
SETTINGS = {
    "preset": "cpu-small", "steps": 2000, "batch_size": 64, "n_points": 512,
    "demos": 10,                # training demos; one more episode is collected and held out (learning curve)
    "demo_seed": 0, "eval_seeds": (0, 1, 2),
    "episodes": 20,             # per evaluation seed
    "max_steps": None,          # episode length (None: the task family's, 200 for Metaworld)
    "eval_every": 250,          # held-out action-MSE points of the learning curve (and rollouts)
    "threads": 2,               # each run trains alone on both cores
    "lr": 1e-3, "warmup": 200,
    "rollout_episodes": 10,     # simulator episodes at each eval point (the paper's top-5 figure); 0: none
    "delta_t": 0.25,            # FlowPolicy's consistency time gap (DDIM ignores it)
    "precision": "fp32",        # fp-train --precision (bf16: the encoder's arg-max search in bfloat16)
    "augment_shift": 0.0,       # fp-train --augment-shift (metres; 0: off)
    "point_encoding": "xyz",    # fp-train --point-encoding (xyz: DP3's; fourier)
    "fourier_octaves": 6,       # fp-train --fourier-octaves (with point_encoding fourier only)
    "compile_search": False,    # fp-train --compile-search (the arg-max search as one compiled graph)
}

# TASK/METHOD/sSEED, in priority order: a session that runs out of time leaves the tail pending and a later
# `fp-bench results` picks it up. Every task at training seed 0, then more seeds where one seed leaves the
# gap between the methods in doubt.
RUNS = (
    "door-open/flowpolicy/s0", "door-open/ddim/s0",
    "assembly/flowpolicy/s0", "assembly/ddim/s0", "button-press-wall/flowpolicy/s0", "button-press-wall/ddim/s0",
    "drawer-open/flowpolicy/s0", "drawer-open/ddim/s0", "hammer/flowpolicy/s0", "hammer/ddim/s0",
    "door-open/flowpolicy/s1", "door-open/flowpolicy/s2", "door-open/ddim/s1", "door-open/ddim/s2",
    "hammer/flowpolicy/s1", "hammer/ddim/s1", "drawer-open/flowpolicy/s1", "drawer-open/ddim/s1",
    "assembly/flowpolicy/s1", "assembly/ddim/s1",
    "hammer/flowpolicy/s2", "hammer/ddim/s2", "drawer-open/flowpolicy/s2", "drawer-open/ddim/s2",
    "assembly/flowpolicy/s2", "assembly/ddim/s2",
)

# Run -> file under the repository root: its EMA weights alone, at most 20 MB.
SHIPPED = {"door-open/flowpolicy/s1": "checkpoints/door-open.pt"}

# A next matrix runs beside the declared one (`fp-bench results --next`), in its own folders, so that the
# declared table stays whole until the next one has every row; None while none is in progress. Its "runs"
# (default: RUNS) name the runs it has. Declared: the development tasks at the test set's recipe (4000 steps,
# bf16), training seed 0, FlowPolicy first: does the recipe chosen for the test set keep the five-task table?
NEXT = {
    "folder": "dev-steps4000-bf16", "work": "runs/results-dev-4000-bf16",
    "report": "runs/results-dev-4000-bf16/RESULTS.md",
    "settings": {"steps": 4000, "eval_every": 500, "precision": "bf16"},
    "runs": tuple(f"{task}/{method}/s0" for method in METHODS
                  for task in ("door-open", "assembly", "button-press-wall", "drawer-open", "hammer")),
}


# The development tasks again at a recipe chosen later, beside NEXT and never in its place, by name (docs/RESULTS.md,
# "The development tasks with the scene shift", declared before its first run): NEXT's runs and settings plus the
# recipe's own, in its own folders (demos collected again, with the state_xyz the shift needs). `fp-bench results
# --next --recipe NAME` runs it, and its report sets each task against NEXT's records ("against", in the table
# dev-against<tables>). The two precision tasks first, FlowPolicy first.
NEXT_MORE_RECIPES = {
    "shift2cm": {"folder": "dev-shift2cm", "work": "runs/results-dev-shift2cm",
                 "report": "runs/results-dev-shift2cm/RESULTS.md", "tables": "-shift2cm", "against": NEXT["folder"],
                 "settings": {**NEXT["settings"], "augment_shift": 0.02},
                 "runs": tuple(f"{task}/{method}/s0" for method in METHODS
                               for task in ("assembly", "hammer", "door-open", "button-press-wall", "drawer-open"))},
    # Fourier features of the points beside the shift, by the rule of docs/RESULTS.md ("A second training seed of
    # Fourier features on 10 demos"), after hammer and sweep: set against the shift recipe's records.
    "fourier-shift2cm": {"folder": "dev-fourier-shift2cm", "work": "runs/results-dev-fourier-shift2cm",
                         "report": "runs/results-dev-fourier-shift2cm/RESULTS.md", "tables": "-fourier-shift2cm",
                         "against": "dev-shift2cm", "against_label": "the shift recipe",
                         "settings": {**NEXT["settings"], "augment_shift": 0.02, "point_encoding": "fourier"},
                         "runs": tuple(f"{task}/{method}/s0" for method in METHODS for task in
                                       ("assembly", "hammer", "door-open", "button-press-wall", "drawer-open"))},
    # Two octaves and the compiled search, by the rule of docs/RESULTS.md ("Two octaves on assembly"), after hammer
    # and sweep scored at least 33/40 with them within 20 minutes: set against the shift recipe's records.
    "fourier2-shift2cm": {"folder": "dev-fourier2-shift2cm", "work": "runs/results-dev-fourier2-shift2cm",
                          "report": "runs/results-dev-fourier2-shift2cm/RESULTS.md", "tables": "-fourier2-shift2cm",
                          "against": "dev-shift2cm", "against_label": "the shift recipe",
                          "settings": {**NEXT["settings"], "augment_shift": 0.02, "point_encoding": "fourier",
                                       "fourier_octaves": 2, "compile_search": True},
                          "runs": tuple(f"{task}/{method}/s0" for method in METHODS for task in
                                        ("assembly", "hammer", "door-open", "button-press-wall", "drawer-open"))},
}


# The test set's runs: every test task, both methods, training seed 0, the development recipe with the
# settings below over SETTINGS (chosen on development tasks only: docs/RESULTS.md, "The declared split").
# Its own folders; `fp-bench results --test` runs it and fills the report's test-set table.
TEST = {
    "work": "runs/results-test", "folder": "test",
    "settings": {"steps": 4000, "eval_every": 500, "precision": "bf16"},
    # one task of each group first, so that a partial table already spans the groups
    "runs": tuple(f"{task}/{method}/s0" for task in (
        "coffee-button", "basketball", "pick-place", "shelf-place", "dial-turn", "peg-insert-side", "push",
        "stick-pull", "window-open", "sweep-into") for method in ("flowpolicy", "ddim")),
}


# More data than the paper's, beside the test set and never in its place (docs/RESULTS.md, "The test set with 20
# demos", declared before its first run): the test set's runs and recipe with 20 training demos, by demo count.
# `fp-bench results --test --demos 20` runs it into its own folders and report tables (their markers' suffix).
# FlowPolicy first, the groups below the paper's figure first (the group goals are FlowPolicy's), then DDIM-10 in
# the same order; the order only says which runs a short session makes first.
_ORDER = ("basketball", "peg-insert-side", "sweep-into", "dial-turn", "window-open", "coffee-button",
          "push", "pick-place", "stick-pull", "shelf-place")
TEST_MORE_DEMOS = {
    20: {"work": "runs/results-test-demos20", "folder": "test-demos20", "tables": "-demos20",
         "settings": {**TEST["settings"], "demos": 20},
         "runs": tuple(f"{task}/{method}/s0" for method in METHODS for task in _ORDER)},
}


# A second training seed beside the test set and never in its place (docs/RESULTS.md, "A second training seed on
# the test set", declared before its first run): TEST's tasks, demos, recipe and evaluation episodes, training seed
# 1 alone differs, by seed. It shares TEST's work folder (the same collected demos; checkpoints are named by seed),
# keeps its own records and tables, and its report sets the two seeds side by side ("beside": seed 0's records), so
# that the methods' gap can be told from one seed's spread. Task by task, both methods each; the tasks whose seed-0
# difference between the methods was largest first. The order only says which runs a short session makes first.
_SEED_ORDER = ("push", "pick-place", "peg-insert-side", "shelf-place", "stick-pull", "basketball", "sweep-into",
               "dial-turn", "window-open", "coffee-button")
TEST_MORE_SEEDS = {
    1: {"work": TEST["work"], "folder": "test-s1", "tables": "-s1", "settings": TEST["settings"],
        "beside": TEST["folder"],
        "runs": tuple(f"{task}/{method}/s1" for task in _SEED_ORDER for method in METHODS)},
}


# The test set again at a recipe chosen later on development tasks, beside the declared tables and never in their
# place, by name (docs/RESULTS.md, "Moving the whole scene in training", whose rule chose it before any of its runs):
# TEST's tasks, demo seed and evaluation episodes at TEST's settings plus its own. Its own folders (its demos are
# collected again, with the state_xyz the shift needs; they hash the same as TEST's). `fp-bench results --test
# --recipe NAME` runs it, and its report sets each task against the declared table ("against": TEST's records),
# the figures its declared rule reads. Task by task, both methods each, the groups below the paper's figure first
# (medium, then easy); the order only says which runs a short session makes first.
_RECIPE_ORDER = ("sweep-into", "peg-insert-side", "basketball", "dial-turn", "window-open", "coffee-button",
                 "push", "pick-place", "stick-pull", "shelf-place")
TEST_MORE_RECIPES = {
    "shift2cm": {"work": "runs/results-test-shift2cm", "folder": "test-shift2cm", "tables": "-shift2cm",
                 "settings": {**TEST["settings"], "augment_shift": 0.02}, "against": TEST["folder"],
                 "runs": tuple(f"{task}/{method}/s0" for task in _RECIPE_ORDER for method in METHODS)},
    # Two octaves of Fourier features and the compiled search beside the shift, by the rule of docs/RESULTS.md ("The
    # development tasks with two octaves and the compiled search"), after its five FlowPolicy runs kept the
    # five-task goal: set against the shift recipe's test table.
    "fourier2-shift2cm": {"work": "runs/results-test-fourier2-shift2cm", "folder": "test-fourier2-shift2cm",
                          "tables": "-fourier2-shift2cm", "against": "test-shift2cm",
                          "against_label": "the shift recipe",
                          "settings": {**TEST["settings"], "augment_shift": 0.02, "point_encoding": "fourier",
                                       "fourier_octaves": 2, "compile_search": True},
                          "runs": tuple(f"{task}/{method}/s0" for task in _RECIPE_ORDER for method in METHODS)},
}


# A second training seed of a later recipe's test table, beside it and never in its place, by (recipe, seed)
# (docs/RESULTS.md, "A second training seed with two octaves and the compiled search", declared before its first
# run): the recipe's tasks, demos (its work folder: the same collected episodes; checkpoints are named by seed),
# settings and evaluation episodes, training seed alone differing. `fp-bench results --test --recipe NAME
# --train-seed N` runs it; its report sets the two seeds side by side ("beside": the recipe's seed-0 records).
# Task by task, both methods each, the tasks whose seed-0 difference between the methods was largest first (ties
# in the table's order); the order only says which runs a short session makes first.
_RECIPE_SEED_ORDER = ("basketball", "peg-insert-side", "stick-pull", "push", "shelf-place", "dial-turn",
                      "window-open", "sweep-into", "pick-place", "coffee-button")
TEST_MORE_RECIPE_SEEDS = {
    ("fourier2-shift2cm", 1): {
        "work": TEST_MORE_RECIPES["fourier2-shift2cm"]["work"], "folder": "test-fourier2-shift2cm-s1",
        "tables": "-fourier2-shift2cm-s1", "settings": TEST_MORE_RECIPES["fourier2-shift2cm"]["settings"],
        "beside": TEST_MORE_RECIPES["fourier2-shift2cm"]["folder"],
        "runs": tuple(f"{task}/{method}/s1" for task in _RECIPE_SEED_ORDER for method in METHODS)},
}
