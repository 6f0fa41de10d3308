"""fp-bench grasp: where the gripper closes, against the object, in a policy's episodes and in the demos.

    fp-eval --ckpt bin-picking.pt --layouts validation --seeds 0,1 --trace runs/bp.npz
    fp-bench grasp --trace runs/bp.npz --demos runs/results/data/bin-picking.zarr --json runs/bp-grasp.json

Reads Metaworld's 39-D simulator state (hand x, y, z at 0:3, the first object's position at 4:7) of an fp-eval
--trace and of a collected dataset (its full_state, action and meta/episode_ends). Per episode: the first step
whose gripper command (action[3]) closes (> 0), the hand's distance to the object there in x-y and its height
above it, and whether the object was lifted afterwards (it rose more than --lift cm above where it started).
Over the episodes: how far the close point follows the object, the least-squares slope of the hand's x (and y)
there against the object's starting x (and y): 1 when the gripper closes where the object is, 0 when it closes
at one place whatever the layout.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

HAND, OBJECT, METAWORLD_STATE = slice(0, 3), slice(4, 7), 39


def episodes(full_state: np.ndarray, action: np.ndarray, episode_ends: np.ndarray):
    """-> [(full_state (T, 39), action (T, Da)), ...] per episode."""
    starts = np.concatenate([[0], episode_ends[:-1]]).astype(int)
    return [(full_state[s:e], action[s:e]) for s, e in zip(starts, episode_ends.astype(int))]


def grasp_of(state: np.ndarray, action: np.ndarray, lift_m: float) -> dict:
    """One episode's first close: {close_step, xy_cm, above_cm, lifted, hand_xy_cm, object_start_xy_cm}
    (close_step and the hand's figures None if it never closes)."""
    closes = np.flatnonzero(action[:, 3] > 0)
    start = [round(100 * float(v), 2) for v in state[0, OBJECT][:2]]
    if len(closes) == 0:
        return {"close_step": None, "xy_cm": None, "above_cm": None, "lifted": False, "hand_xy_cm": None,
                "object_start_xy_cm": start}
    t = int(closes[0])
    hand, obj = state[t, HAND], state[t, OBJECT]
    lifted = bool((state[t:, OBJECT][:, 2] - state[0, OBJECT][2]).max() > lift_m)
    return {"close_step": t, "xy_cm": round(100 * float(np.linalg.norm(hand[:2] - obj[:2])), 2),
            "above_cm": round(100 * float(hand[2] - obj[2]), 2), "lifted": lifted,
            "hand_xy_cm": [round(100 * float(v), 2) for v in hand[:2]], "object_start_xy_cm": start}


def follows(rows: list[dict]) -> dict | None:
    """The slope of the close point's x and y against the object's starting x and y, with their spreads (cm);
    None with fewer than 3 closes."""
    rs = [r for r in rows if r.get("hand_xy_cm") is not None]
    if len(rs) < 3:
        return None
    hand, obj = np.array([r["hand_xy_cm"] for r in rs]), np.array([r["object_start_xy_cm"] for r in rs])
    slope = [float(np.polyfit(obj[:, k], hand[:, k], 1)[0]) if obj[:, k].std() > 0 else None for k in range(2)]
    return {"slope_xy": [None if v is None else round(v, 2) for v in slope],
            "hand_std_xy_cm": [round(float(v), 2) for v in hand.std(0)],
            "object_std_xy_cm": [round(float(v), 2) for v in obj.std(0)],
            "hand_mean_xy_cm": [round(float(v), 2) for v in hand.mean(0)]}


def summarize(rows: list[dict]) -> dict:
    """The median close distance and the share of lifted objects, over all episodes and by outcome."""
    def part(rs):
        xy = [r["xy_cm"] for r in rs if r["xy_cm"] is not None]
        return {"episodes": len(rs), "closed": len(xy), "lifted": sum(r["lifted"] for r in rs),
                "xy_cm_median": round(float(np.median(xy)), 2) if xy else None,
                "xy_cm_range": [min(xy), max(xy)] if xy else None}
    out = {"all": part(rows), "follows": follows(rows)}
    if any("success" in r for r in rows):
        out |= {"successes": part([r for r in rows if r.get("success")]),
                "failures": part([r for r in rows if not r.get("success")])}
    return out


def check_state(full_state: np.ndarray, what: str) -> None:
    if full_state.ndim != 2 or full_state.shape[1] != METAWORLD_STATE:
        raise ValueError(f"{what}: full_state of shape {full_state.shape}, expected (T, {METAWORLD_STATE}) "
                         "(Metaworld's simulator state)")


def trace_rows(path: str, lift_m: float) -> list[dict]:
    from flowpolicy.sim_worker.trace import load_trace
    t = load_trace(path)
    check_state(t["full_state"], path)
    eps = episodes(t["full_state"], t["action"], t["episode_ends"])
    return [{"seed": int(t["seed"][i]), "episode": int(t["episode"][i]), "success": bool(t["success"][i]),
             **grasp_of(s, a, lift_m)} for i, (s, a) in enumerate(eps)]


def demo_rows(path: str, lift_m: float) -> list[dict]:
    import zarr
    try:
        g = zarr.open_group(path, mode="r")
        full_state, action, ends = g["data/full_state"][:], g["data/action"][:], g["meta/episode_ends"][:]
    except (FileNotFoundError, KeyError) as e:
        raise ValueError(f"demos {path}: not a collected dataset with full_state ({e})") from None
    check_state(full_state, path)
    return [{"demo": i, **grasp_of(s, a, lift_m)} for i, (s, a) in enumerate(episodes(full_state, action, ends))]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-bench grasp", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trace", required=True, help="an fp-eval --trace .npz")
    p.add_argument("--demos", help="a collected dataset (.zarr) to set beside it")
    p.add_argument("--lift", type=float, default=2.0, help="cm the object must rise to count as lifted (default 2)")
    p.add_argument("--json", help="write the per-episode rows and the summary here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        result = {"trace": args.trace, "lift_cm": args.lift, "episodes": trace_rows(args.trace, args.lift / 100)}
        result["summary"] = summarize(result["episodes"])
        if args.demos:
            result |= {"demos": args.demos, "demo_episodes": demo_rows(args.demos, args.lift / 100)}
            result["demo_summary"] = summarize(result["demo_episodes"])
    except ValueError as e:
        print(f"fp-bench grasp: error: {e}", file=sys.stderr)
        return 2
    text = json.dumps({k: v for k, v in result.items() if k not in ("episodes", "demo_episodes")}, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
