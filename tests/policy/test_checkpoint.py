import json
import pickle

import pytest
import torch
from safetensors.torch import save_file

from flowpolicy.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from tests.helpers import make_tiny_policy


def test_round_trip_gives_identical_actions(tmp_path):
    policy = make_tiny_policy(seed=3)
    raw = make_tiny_policy(seed=4)
    path = save_checkpoint(tmp_path / "m.pt", raw, task="door-open", obs_meta={"camera": "corner2"},
                           provenance={"steps": 5}, ema_state=policy.state_dict())
    ck = load_checkpoint(path)
    assert (ck.task, ck.method, ck.name, ck.obs_meta, ck.provenance) == ("door-open", "flowpolicy", "m", {"camera": "corner2"}, {"steps": 5})
    assert ck.spec == policy.spec and ck.raw_state is not None
    obs = torch.randn(2, 2, 64, 3), torch.randn(2, 2, 9)
    noise = torch.randn(2, 4, 4)
    with torch.inference_mode():
        assert torch.equal(ck.policy.predict_action(*obs, noise=noise), policy.predict_action(*obs, noise=noise))
    assert not ck.policy.training


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("writer", ["pickle", "torch"])
def test_malicious_pickle_is_never_executed(tmp_path, writer):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    payload = {"state_dict": _Exploit(marker)}
    if writer == "pickle":
        path.write_bytes(pickle.dumps(payload))
    else:
        torch.save(payload, path)
    with pytest.raises(CheckpointError, match="refusing to unpickle"):
        load_checkpoint(path)
    assert not marker.exists()


def test_corrupt_truncated_and_foreign_files_are_refused(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", make_tiny_policy(), task="t")
    data = good.read_bytes()
    cases = {
        "missing.pt": None,
        "empty.pt": b"",
        "truncated.pt": data[: len(data) // 2],
        "garbage.pt": b"\x01\x02not a checkpoint at all" * 10,
    }
    for name, content in cases.items():
        if content is not None:
            (tmp_path / name).write_bytes(content)
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(tmp_path / name)
        assert "\n" not in str(e.value) and name in str(e.value)
    save_file({"w": torch.zeros(2)}, str(tmp_path / "foreign.pt"))
    with pytest.raises(CheckpointError, match="not a FlowPolicy checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


def _rewrite(src, dst, meta_update=None, drop=None):
    from safetensors import safe_open
    with safe_open(str(src), "pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys() if k != drop}
    meta.update(meta_update or {})
    save_file(tensors, str(dst), metadata=meta)


def test_wrong_version_bad_header_and_mismatched_weights_are_refused(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", make_tiny_policy(), task="t")
    _rewrite(good, tmp_path / "v9.pt", {"format_version": "9"})
    with pytest.raises(CheckpointError, match="version '9'"):
        load_checkpoint(tmp_path / "v9.pt")
    _rewrite(good, tmp_path / "hdr.pt", {"header": "{not json"})
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(tmp_path / "hdr.pt")
    _rewrite(good, tmp_path / "drop.pt", drop="ema/unet.final_conv.1.weight")
    with pytest.raises(CheckpointError, match="weights do not match"):
        load_checkpoint(tmp_path / "drop.pt")
    header = json.loads(__import__("safetensors").safe_open(str(good), "pt").metadata()["header"])
    header["config"]["spec"]["n_points"] = -1
    _rewrite(good, tmp_path / "cfg.pt", {"header": json.dumps(header)})
    with pytest.raises(CheckpointError, match="invalid config"):
        load_checkpoint(tmp_path / "cfg.pt")


def _header(path):
    from safetensors import safe_open
    with safe_open(str(path), "pt") as f:
        return json.loads(f.metadata()["header"])


LIES = {  # what a 585 KiB-class file's header may claim; each would cost gigabytes if believed
    "n_points": (("spec", "n_points"), 10_000_000, "spec.n_points"),
    "down_dims": (("network", "down_dims"), [8192, 16384], "weights do not match"),
    "point_dims": (("network", "point_dims"), [4096, 65536], "weights do not match"),
    "ddim_steps": (("ddim", "num_train_timesteps"), 1_000_000_000, "ddim.num_train_timesteps"),
}


@pytest.mark.parametrize("lie", sorted(LIES))
def test_a_lying_header_is_refused_in_one_line(tmp_path, lie):
    (section, key), value, reason = LIES[lie]
    good = save_checkpoint(tmp_path / "good.pt", make_tiny_policy(), task="t")
    header = _header(good)
    header["config"][section][key] = value
    _rewrite(good, tmp_path / "lying.pt", {"header": json.dumps(header)})
    with pytest.raises(CheckpointError, match=reason) as e:
        load_checkpoint(tmp_path / "lying.pt")
    assert "\n" not in str(e.value) and len(str(e.value)) < 400


def test_lying_headers_cost_fp_serve_no_more_than_a_normal_start(tmp_path):
    """fp-serve refuses each lying file with exit 2 and one line; peak RSS stays far below 1 GB."""
    import subprocess
    import sys
    good = save_checkpoint(tmp_path / "good.pt", make_tiny_policy(), task="t")
    # VmHWM: this process's own peak RSS (ru_maxrss would also count the forking parent's pages)
    probe = ("import sys; from flowpolicy.server.cli import main; rc = main(sys.argv[1:]); "
             "print([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM:')][0]); sys.exit(rc)")
    for lie in ("n_points", "down_dims"):
        (section, key), value, reason = LIES[lie]
        header = _header(good)
        header["config"][section][key] = value
        path = tmp_path / f"{lie}.pt"
        _rewrite(good, path, {"header": json.dumps(header)})
        r = subprocess.run([sys.executable, "-c", probe, "--ckpt", str(path), "--port", "0", "--metrics-port", "-1",
                            "--device", "cpu"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        errors = [line for line in r.stderr.splitlines() if line.startswith("fp-serve: error:")]
        assert len(errors) == 1 and reason in errors[0] and "Traceback" not in r.stderr
        peak_kib = int(r.stdout.split()[-1])  # kB
        assert peak_kib < 1024 * 1024, f"{lie}: peak RSS {peak_kib / 1024:.0f} MiB"


def test_stored_tensor_of_the_wrong_shape_is_refused_before_loading(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", make_tiny_policy(), task="t")
    from safetensors import safe_open
    with safe_open(str(good), "pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    tensors["ema/state_normalizer.scale"] = torch.ones(10)
    save_file(tensors, str(tmp_path / "shape.pt"), metadata=meta)
    with pytest.raises(CheckpointError, match=r"ema/state_normalizer.scale: the header's config needs F32 \[9\]"):
        load_checkpoint(tmp_path / "shape.pt")
