"""Layout seeds: which object/goal layout an episode gets, as a function of (seed, episode) only.

Demo collection, validation and evaluation draw from separate streams: evaluation never replays the
layouts the demonstrations were recorded on (unless asked to, with layouts="demo"), and settings can be
chosen on validation layouts (fp-train --rollout-layouts validation) without ever looking at the
evaluation episodes that the results table reports. The seed of episode i
under run seed s is SeedSequence([stream, s, i]) reduced to a 31-bit integer: any two runs with the
same seeds see the same layouts, whatever else they ran before.
"""

from __future__ import annotations

import numpy as np

LAYOUTS = {"demo": 0xDE3D, "eval": 0xE7A1, "validation": 0x7A11}


def layout_seed(seed: int, episode: int, layouts: str = "eval") -> int:
    """Environment seed for episode ``episode`` of a run seeded ``seed``: int in [0, 2**31)."""
    if layouts not in LAYOUTS:
        raise ValueError(f"layouts must be one of {sorted(LAYOUTS)}, got {layouts!r}")
    if seed < 0 or episode < 0:
        raise ValueError(f"seed and episode must be >= 0, got {seed}, {episode}")
    state = np.random.SeedSequence([LAYOUTS[layouts], int(seed), int(episode)]).generate_state(1, np.uint32)
    return int(state[0] >> 1)


def parse_seeds(text: str) -> list[int]:
    """"0,1,2" or "0-4" or "3" -> [0, 1, 2] / [0, 1, 2, 3, 4] / [3]; ValueError with one line."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                seeds.extend(range(int(lo), int(hi) + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise ValueError(f"bad seed list {text!r}: use e.g. 0,1,2 or 0-4") from None
    if not seeds or any(s < 0 for s in seeds):
        raise ValueError(f"bad seed list {text!r}: need non-negative integers, e.g. 0,1,2")
    return seeds
