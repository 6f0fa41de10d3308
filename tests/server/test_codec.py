"""Codec: any ActRequest decodes to arrays of the model's exact shape, or is refused typed."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flowpolicy.policy.config import PolicySpec
from flowpolicy.server.codec import decode_act_request, decode_tensor, encode_tensor
from flowpolicy.server.requests import ActInput
from flowpolicy.server.errors import InvalidArgument, NotFound, ServingError
from flowpolicy.v1 import policy_pb2 as pb

SPEC = PolicySpec(n_points=8, state_dim=3, action_dim=2)
SPECS = {"door-open": SPEC}


def good_request(**kw) -> pb.ActRequest:
    rng = np.random.default_rng(0)
    req = pb.ActRequest(
        request_id="r1", model="door-open",
        observation=pb.Observation(points=encode_tensor(rng.normal(size=(8, 3))),
                                   agent_pos=encode_tensor(rng.normal(size=(3,)))))
    for k, v in kw.items():
        setattr(req, k, v)
    return req


def test_good_request_decodes_zero_copy():
    req = good_request(noise_seed=7, reset=True, timeout_ms=250)
    inp = decode_act_request(req, SPECS)
    assert isinstance(inp, ActInput)
    assert inp.points.shape == (8, 3) and inp.points.dtype == np.float32
    assert inp.agent_pos.shape == (3,)
    assert inp.noise_seed == 7 and inp.reset and inp.timeout_s == pytest.approx(0.25)
    assert not inp.points.flags.writeable  # a view of the message bytes, not a copy
    assert isinstance(inp.points.base, bytes) or isinstance(inp.points.base.base, bytes)


def test_round_trip_is_exact_little_endian():
    a = np.arange(24, dtype=np.float32).reshape(8, 3) / 7
    t = encode_tensor(a)
    assert t.data[:4] == struct.pack("<f", a[0, 0])
    np.testing.assert_array_equal(decode_tensor(t, "x", (8, 3)), a)


def test_model_may_be_omitted_with_one_model_and_unset_seed_is_none():
    inp = decode_act_request(good_request(model=""), SPECS)
    assert inp.model == "door-open" and inp.noise_seed is None and inp.timeout_s is None


@pytest.mark.parametrize("mutate, code, field, expected", [
    (lambda r: setattr(r, "request_id", ""), "INVALID_ARGUMENT", "request_id", "non-empty"),
    (lambda r: setattr(r, "request_id", "x" * 129), "INVALID_ARGUMENT", "request_id", "128"),
    (lambda r: setattr(r, "model", "nope"), "NOT_FOUND", "nope", "door-open"),
    (lambda r: r.ClearField("observation"), "INVALID_ARGUMENT", "observation", "Observation"),
    (lambda r: r.observation.ClearField("points"), "INVALID_ARGUMENT", "observation.points", "(8, 3)"),
    (lambda r: r.observation.ClearField("agent_pos"), "INVALID_ARGUMENT", "observation.agent_pos", "(3,)"),
    (lambda r: setattr(r.observation.points, "dtype", pb.DTYPE_UNSPECIFIED), "INVALID_ARGUMENT",
     "observation.points.dtype", "DTYPE_FLOAT32"),
    (lambda r: r.observation.points.shape.__setitem__(0, 7), "INVALID_ARGUMENT", "observation.points.shape", "(8, 3)"),
    (lambda r: r.observation.agent_pos.shape.append(1), "INVALID_ARGUMENT", "observation.agent_pos.shape", "(3,)"),
    (lambda r: setattr(r.observation.points, "data", r.observation.points.data[:-4]), "INVALID_ARGUMENT",
     "observation.points.data", "96 bytes"),
    (lambda r: setattr(r.observation.agent_pos, "data", struct.pack("<3f", 1, math.nan, 2)), "INVALID_ARGUMENT",
     "observation.agent_pos.data", "finite"),
    (lambda r: setattr(r.observation.agent_pos, "data", struct.pack("<3f", 1, math.inf, 2)), "INVALID_ARGUMENT",
     "observation.agent_pos.data", "finite"),
    (lambda r: setattr(r, "timeout_ms", 10**9), "INVALID_ARGUMENT", "timeout_ms", "at most"),
])
def test_each_bad_field_is_named_with_its_expected_value(mutate, code, field, expected):
    req = good_request()
    mutate(req)
    with pytest.raises(ServingError) as ei:
        decode_act_request(req, SPECS)
    err = ei.value
    assert err.code == code
    assert field in err.message and expected in err.message
    assert "\n" not in err.message


def test_empty_model_with_several_models_is_ambiguous():
    with pytest.raises(InvalidArgument, match="model: expected one of a, b"):
        decode_act_request(good_request(model=""), {"a": SPEC, "b": SPEC})


# ---- property: any message -> valid arrays or a typed error ------------------------------------

def arbitrary_tensors():
    return st.builds(
        lambda shape, dtype, data: pb.Tensor(shape=shape, dtype=dtype, data=data),
        shape=st.lists(st.integers(min_value=-2, max_value=10), min_size=0, max_size=4),
        dtype=st.sampled_from([0, 1, 2, 77]), data=st.binary(max_size=128))


def near_valid_tensors(shape):
    """Right dtype and shape, values anywhere in float32 (NaN and Inf included), maybe cut short."""
    n = int(np.prod(shape))
    finite = st.floats(width=32, allow_nan=False, allow_infinity=False)
    anything = st.floats(width=32, allow_nan=True, allow_infinity=True)
    vals = st.lists(finite, min_size=n, max_size=n) | st.lists(anything, min_size=n, max_size=n)
    return st.builds(
        lambda v, cut: pb.Tensor(shape=list(shape), dtype=pb.DTYPE_FLOAT32, data=struct.pack(f"<{n}f", *v)[:cut]),
        vals, st.sampled_from([None] * 8 + [-1, 4]))


def often(p: float) -> st.SearchStrategy[bool]:
    return st.integers(0, 99).map(lambda i: i < 100 * p)


@st.composite
def requests(draw) -> pb.ActRequest:
    """Mostly near-valid requests (so both outcomes are common), some entirely arbitrary."""
    def tensor(shape):
        return draw(near_valid_tensors(shape)) if draw(often(0.85)) else draw(arbitrary_tensors())
    obs = pb.Observation()
    if draw(often(0.95)):
        obs.points.CopyFrom(tensor((8, 3)))
    if draw(often(0.95)):
        obs.agent_pos.CopyFrom(tensor((3,)))
    req = pb.ActRequest(
        request_id=draw(st.text(min_size=1, max_size=20)) if draw(often(0.9)) else draw(st.text(max_size=140)),
        model=draw(st.sampled_from(["", "door-open"])) if draw(often(0.9)) else draw(st.text(max_size=12)),
        reset=draw(st.booleans()),
        timeout_ms=draw(st.integers(0, 10_000)) if draw(often(0.9)) else draw(st.integers(0, 2**32 - 1)))
    if draw(often(0.95)):
        req.observation.CopyFrom(obs)
    if draw(st.booleans()):
        req.noise_seed = draw(st.integers(0, 2**64 - 1))
    return req


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(requests())
def test_any_request_decodes_valid_or_is_refused_typed(req):
    # Also through the wire format: what the server receives is the parsed serialization.
    req = pb.ActRequest.FromString(req.SerializeToString())
    try:
        inp = decode_act_request(req, SPECS)
    except (InvalidArgument, NotFound) as e:
        assert e.message and "\n" not in e.message and len(e.message) < 300
        return
    assert inp.points.shape == (SPEC.n_points, 3) and inp.points.dtype == np.float32
    assert inp.agent_pos.shape == (SPEC.state_dim,) and inp.agent_pos.dtype == np.float32
    assert np.isfinite(inp.points).all() and np.isfinite(inp.agent_pos).all()
    assert inp.model == "door-open" and 0 < len(inp.request_id) <= 128


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_parse_error_or_typed_result(blob):
    from google.protobuf.message import DecodeError
    try:
        req = pb.ActRequest.FromString(blob)
    except DecodeError:
        return  # gRPC refuses these before the servicer sees them
    try:
        decode_act_request(req, SPECS)
    except ServingError:
        pass


def test_status_names_are_grpc_codes_and_cover_every_serving_error():
    import grpc

    from flowpolicy.server import errors
    from flowpolicy.server.codec import STATUS_CODES, error_response

    for name, number in STATUS_CODES.items():
        assert grpc.StatusCode[name].value[0] == number
    kinds = [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, ServingError)]
    assert len(kinds) >= 7 and all(k.code in STATUS_CODES for k in kinds)
    resp = error_response("r1", "door-open", "RESOURCE_EXHAUSTED", "queue full")
    assert (resp.request_id, resp.status.code, resp.status.message) == ("r1", 8, "queue full")
    assert not resp.HasField("timings")
