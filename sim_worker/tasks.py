"""Task names and per-family settings: which simulator, episode length, camera and workspace crop.

Metaworld tasks are addressed by short name (``door-open``) or full id (``door-open-v3``); Adroit
hand tasks by ``adroit-door`` / ``adroit-hammer`` / ``adroit-pen`` / ``adroit-relocate`` or the
gymnasium id (``AdroitHandDoor-v1``): ``hammer`` is Metaworld's hammer-v3.
Unknown names raise TaskError whose str() is one line listing the close matches.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

# The 50 Metaworld v3 tasks (metaworld.env_dict.ALL_V3_ENVIRONMENTS in metaworld 3.1.1), listed here
# so that resolving a name does not import the simulator; tests check the list against metaworld.
METAWORLD_TASKS: tuple[str, ...] = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
    "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button", "coffee-pull",
    "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock", "door-open", "door-unlock",
    "hand-insert", "drawer-close", "drawer-open", "faucet-open", "faucet-close", "hammer",
    "handle-press-side", "handle-press", "handle-pull-side", "handle-pull", "lever-pull",
    "pick-place-wall", "pick-out-of-hole", "pick-place", "plate-slide", "plate-slide-side",
    "plate-slide-back", "plate-slide-back-side", "peg-insert-side", "peg-unplug-side", "soccer",
    "stick-push", "stick-pull", "push", "push-wall", "push-back", "reach", "reach-wall",
    "shelf-place", "sweep-into", "sweep", "window-open", "window-close",
)

# Adroit hand tasks (gymnasium-robotics) -> registered env id.
ADROIT_TASKS: dict[str, str] = {
    "adroit-door": "AdroitHandDoor-v1",
    "adroit-hammer": "AdroitHandHammer-v1",
    "adroit-pen": "AdroitHandPen-v1",
    "adroit-relocate": "AdroitHandRelocate-v1",
}

Bounds = tuple[float, float, float, float, float, float]  # xmin, xmax, ymin, ymax, zmin, zmax (world, m)


@dataclass(frozen=True)
class Family:
    """Settings shared by a family of tasks (one simulator, one scene layout)."""

    name: str
    max_steps: int              # episode length for demos and evaluation
    camera: str
    camera_pos: tuple[float, float, float] | None  # overrides the model's camera position (DP3 does)
    image_size: int
    crop: Bounds
    n_points: int


# Metaworld: DP3's camera (corner2 moved to [0.6, 0.295, 0.8]) at 128x128, 200 steps per episode, 512 points
# (the results table's; the paper samples 1024 on Metaworld: `--n-points 1024`).
# The crop keeps the objects, gripper and lower forearm above the table and drops the floor, the
# background, the upper arm and the pedestal (world frame: the table top is the plane z = 0). Its floor
# sits 5 mm above the table top, as DP3's does (z > -0.795 with the camera 0.8 m above the table): the
# table plane's points lie within z (-0.005, 0.002) and would otherwise take over half of the sampled points.
METAWORLD = Family("metaworld", 200, "corner2", (0.6, 0.295, 0.8), 128,
                   (-0.6, 0.6, 0.3, 1.0, 0.005, 0.6), 512)

# Adroit: the camera that sees the whole table (and the door frame) at 84x84, 300 steps (DP3's
# evaluation length); the crop keeps the table top and everything above it up to 0.8 m.
ADROIT = Family("adroit", 300, "vil_camera", None, 84, (-0.5, 0.5, -0.5, 0.6, -0.01, 0.8), 512)


def keeps_table(crop: Bounds) -> bool:
    """Whether a Metaworld world-frame crop keeps the table plane (its floor below the table top, z = 0)."""
    return crop[4] < 0


@dataclass(frozen=True)
class Task:
    name: str       # canonical short name: "door-open", "adroit-pen"
    env_id: str     # "door-open-v3" / "AdroitHandPen-v1"
    family: Family

    @property
    def kind(self) -> str:
        return self.family.name


class TaskError(ValueError):
    """Unknown task name; str() is one line with the close matches."""


def all_task_names() -> list[str]:
    return list(METAWORLD_TASKS) + list(ADROIT_TASKS)


def resolve_task(name: str) -> Task:
    """"door-open" / "door-open-v3" / "adroit-door" / "AdroitHandDoor-v1" -> Task."""
    key = name.strip()
    low = key.lower()
    short = low[:-3] if low.endswith("-v3") else low
    if short in METAWORLD_TASKS:
        return Task(short, f"{short}-v3", METAWORLD)
    if low in ADROIT_TASKS:
        return Task(low, ADROIT_TASKS[low], ADROIT)
    for short_name, env_id in ADROIT_TASKS.items():
        if low == env_id.lower():
            return Task(short_name, env_id, ADROIT)
    choices = all_task_names()
    # Partial names ("drawer") match by substring first; typos ("asembly") by similarity.
    close = [c for c in choices if short and short in c]
    close += [c for c in difflib.get_close_matches(short, choices, n=5, cutoff=0.6) if c not in close]
    close = close[:6]
    hint = f"; did you mean: {', '.join(close)}" if close else f"; known: {', '.join(choices)}"
    raise TaskError(f"unknown task {name!r}{hint}")
