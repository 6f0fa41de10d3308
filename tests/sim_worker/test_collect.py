"""Expert demo collection writes a dataset the core reads; DP3 import / validation; clear errors."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zarr

from flowpolicy.policy.dataset import DatasetError, DatasetWriter, read_dataset
from flowpolicy.sim_worker.collect import collect
from flowpolicy.sim_worker.collect_cli import main as collect_main
from flowpolicy.sim_worker.dp3_import import DatasetCheckError, import_dp3, validate


def _exit_code(fn, argv):
    try:
        return fn(argv)
    except SystemExit as e:
        return e.code


def test_expert_episode_becomes_a_valid_dataset(tmp_path):
    out = tmp_path / "bpw.zarr"
    r = collect("button-press-wall", 1, out, seed=0, max_steps=100, depth=True, progress=False)
    assert (r.kept, r.tried, r.mean_length, r.interrupted) == (1, 1, 100.0, False)
    data = read_dataset(out, load_optional=True)
    assert data.n_episodes == 1 and data.n_frames == 100
    assert data.data["point_cloud"].shape == (100, 512, 3)
    assert data.data["state"].shape == (100, 9) and data.data["action"].shape == (100, 4)
    assert data.data["depth"].shape == (100, 128, 128) and data.data["full_state"].shape == (100, 39)
    assert np.abs(data.data["action"]).max() <= 1.0          # the executed (clipped) actions
    a = data.attrs
    assert a["task"] == "button-press-wall" and a["observation"]["camera"] == "corner2"
    assert a["observation"]["n_points"] == 512 and a["seed"] == 0 and "mujoco" in a["versions"]
    assert a["layouts"]["stream"] == "demo" and a["layouts"]["kept_indices"] == [0]
    assert a["layouts"]["first_success_steps"][0] < 95
    assert a["state_xyz"] == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]     # what fp-train --augment-shift moves


def test_failed_episodes_are_not_kept(tmp_path):
    # 20 steps is far too short for the expert to press the button: nothing is kept
    r = collect("button-press-wall", 1, tmp_path / "none.zarr", max_steps=20, max_tries=2, progress=False)
    assert (r.kept, r.tried) == (0, 2)


def test_ctrl_c_leaves_the_finished_episodes(tmp_path):
    out = tmp_path / "int.zarr"
    proc = subprocess.Popen([sys.executable, "-m", "flowpolicy.sim_worker.collect_cli", "--task", "button-press-wall",
                             "--episodes", "50", "--max-steps", "90", "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # a test run started in the background (`cmd &` in a script) inherits SIGINT ignored,
                            # and Python then installs no KeyboardInterrupt handler: give the child Ctrl-C back
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        ends = []
        while len(ends) < 1 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)  # polling for a condition (an episode on disk), not a timed wait
            try:
                ends = zarr.open_group(str(out), mode="r")["meta/episode_ends"][:]
            except Exception:
                ends = []
        assert len(ends) >= 1, proc.stderr.read() if proc.poll() is not None else "no episode within 60 s"
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert stdout.startswith("interrupted: kept ")
    data = read_dataset(out)
    assert data.n_episodes >= 1 and data.n_frames == 90 * data.n_episodes


def _dp3_dataset(path, episodes=2, length=10, state_dim=24, action_dim=28, n=512, img_len=None):
    """A dataset in the layout DP3's pipeline writes (xyz+rgb clouds, images, depth)."""
    rng = np.random.default_rng(0)
    t = episodes * length
    w = DatasetWriter(path, {"source": "dp3"})
    for _ in range(episodes):
        w.add_episode(rng.normal(size=(length, n, 6)).astype(np.float32),
                      rng.normal(size=(length, state_dim)).astype(np.float32),
                      rng.uniform(-1, 1, (length, action_dim)).astype(np.float32),
                      depth=rng.uniform(0.5, 1, (length, 84, 84)).astype(np.float32),
                      img=rng.integers(0, 255, (length, 84, 84, 3), dtype=np.uint8))
    w.close()
    if img_len is not None:
        zarr.open_group(str(path), mode="r+")["data/img"].resize((img_len, 84, 84, 3))
    return t


def test_dp3_dataset_validates_and_imports(tmp_path):
    src = tmp_path / "door_dp3.zarr"
    _dp3_dataset(src)
    summary, _ = validate(src, "adroit-door")
    assert (summary.episodes, summary.frames, summary.n_points, summary.channels) == (2, 20, 512, 6)
    out = tmp_path / "door.zarr"
    import_dp3(src, out, "adroit-door")
    data = read_dataset(out, load_optional=True)
    assert data.data["point_cloud"].shape == (20, 512, 6) and data.data["img"].shape == (20, 84, 84, 3)
    assert data.attrs["task"] == "adroit-door" and data.attrs["observation"]["frame"] == "dp3"
    np.testing.assert_array_equal(data.episode_ends, [10, 20])


def test_bad_datasets_get_one_clear_line(tmp_path, capsys):
    src = tmp_path / "pen_dp3.zarr"
    _dp3_dataset(src, action_dim=24)
    with pytest.raises(DatasetCheckError, match="data/action has 24 dims, task adroit-door uses 28"):
        validate(src, "adroit-door")
    short = tmp_path / "short_img.zarr"
    _dp3_dataset(short, img_len=15)
    with pytest.raises((DatasetError, DatasetCheckError), match="data/img has 15 frames"):
        validate(short)
    os.makedirs(tmp_path / "empty.zarr")
    assert _exit_code(collect_main, ["--check", str(tmp_path / "empty.zarr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-collect: error: ") and "\n" not in err
    argv = ["--import-dp3", str(src), "--task", "adroit-door", "--out", str(tmp_path / "o")]
    assert _exit_code(collect_main, argv) == 2
    assert "uses 28" in capsys.readouterr().err


def test_cli_errors(tmp_path, capsys):
    assert _exit_code(collect_main, ["--task", "drawer", "--out", str(tmp_path / "x.zarr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "fp-collect: error: unknown task 'drawer'; did you mean: drawer-close, drawer-open"
    assert _exit_code(collect_main, ["--task", "adroit-pen", "--out", str(tmp_path / "p.zarr")]) == 2
    assert "import a DP3-format dataset" in capsys.readouterr().err
    assert _exit_code(collect_main, ["--task", "reach", "--out", str(tmp_path / "r.zarr"), "--crop", "1,2"]) == 2
    assert "--crop needs 6" in capsys.readouterr().err


def test_defaults_are_the_results_tables_protocol():
    # 11 demos (fp-train holds the last one out) of 512 points: what docs/RESULTS.md's runs collected.
    from flowpolicy.sim_worker.collect_cli import build_parser
    from flowpolicy.sim_worker.observation import ObsConfig

    assert build_parser().parse_args(["--task", "hammer", "--out", "x"]).episodes == 11
    assert ObsConfig.for_task("hammer").n_points == 512
