"""What the sim_worker command lines share: the observation pipeline flags."""

from __future__ import annotations

import argparse
import json

from flowpolicy.sim_worker.observation import ObsConfig


def add_obs_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("observation pipeline (defaults: the task family's, or what the model was trained on)")
    g.add_argument("--camera", help="MuJoCo camera name (Metaworld corner2, Adroit vil_camera)")
    g.add_argument("--image-size", type=int, help="depth image size in pixels (128 Metaworld, 84 Adroit)")
    g.add_argument("--crop", help="world-frame workspace box xmin,xmax,ymin,ymax,zmin,zmax (metres); "
                                    "write --crop=-0.6,0.6,... when it starts with a minus")
    g.add_argument("--n-points", type=int, help="points per observation after FPS (512 or 1024)")
    g.add_argument("--camera-pos", help="move the camera to x,y,z (world, metres; --camera-pos=-1,... for a leading minus)")


def parse_floats(text: str | None, n: int, flag: str) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} needs {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise ValueError(f"{flag} needs {n} comma-separated numbers, got {len(vals)}")
    return vals


def obs_overrides(args) -> dict:
    """The observation flags the user gave: {field: value} (None where not given)."""
    return {"camera": args.camera, "image_size": args.image_size, "n_points": args.n_points,
            "crop": parse_floats(args.crop, 6, "--crop"), "camera_pos": parse_floats(args.camera_pos, 3, "--camera-pos")}


def obs_config_from_args(args, task, base: ObsConfig | None = None) -> ObsConfig:
    """The task defaults (or ``base``) with whatever observation flags the user gave."""
    return (base or ObsConfig.for_task(task)).with_overrides(**obs_overrides(args))


def write_json(path: str | None, obj) -> None:
    """The --json output of a command, if it was asked for."""
    if path:
        with open(path, "w") as f:
            json.dump(obj, f, indent=2)
