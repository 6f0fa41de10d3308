"""Startup checks and error messages: TLS files checked before any model loads, client strings
echoed in errors cut to 128 characters, a warning for plaintext on a non-loopback address,
/metrics on its own --metrics-host."""

from __future__ import annotations

import http.client
import shutil
import urllib.error
import urllib.request

import grpc
import numpy as np
import pytest

from flowpolicy.server.app import ServeError, ServeOptions, is_loopback, server_credentials
from flowpolicy.server.cli import main
from flowpolicy.server.errors import MAX_ECHO_CHARS, clip
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from tests.server.serving_helpers import make_certs, start_server
from tests.server.test_server_act import act_request


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot create test certificates")
    return make_certs(tmp_path_factory.mktemp("certs"))


def test_mismatched_tls_key_is_one_line_before_any_model_loads(certs, tiny_checkpoint, capsys, caplog):
    caplog.set_level("INFO")
    rc = main(["--ckpt", tiny_checkpoint, "--port", "0", "--metrics-port", "-1",
               "--tls-cert", str(certs["server"]), "--tls-key", str(certs["client_key"])])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err == [f"fp-serve: error: --tls-key {certs['client_key']} does not match the certificate in "
                   f"--tls-cert {certs['server']}"]
    assert not any("loaded" in r.getMessage() for r in caplog.records)  # refused before loading the model


def test_unparsable_tls_files_are_named(certs, tmp_path):
    bad = tmp_path / "bad.pem"
    bad.write_text("-----BEGIN CERTIFICATE-----\nnot base64 at all\n-----END CERTIFICATE-----\n")
    with pytest.raises(ServeError, match="not a valid PEM certificate and private key"):
        server_credentials(ServeOptions(tls_cert=str(bad), tls_key=str(certs["server_key"])))
    with pytest.raises(ServeError, match="--tls-client-ca .*bad.pem: not a valid PEM CA bundle"):
        server_credentials(ServeOptions(tls_cert=str(certs["server"]), tls_key=str(certs["server_key"]),
                                        tls_client_ca=str(bad)))
    assert server_credentials(ServeOptions(tls_cert=str(certs["server"]), tls_key=str(certs["server_key"]),
                                           tls_client_ca=str(certs["ca"]))) is not None


def test_client_strings_in_errors_are_cut_to_128_characters(server):
    name = "m" * 10_000
    assert clip(name) == "m" * MAX_ECHO_CHARS + "..."
    with grpc.insecure_channel(server.address) as ch:
        stub = pb_grpc.PolicyServiceStub(ch)
        with pytest.raises(grpc.RpcError) as e:
            stub.GetModelInfo(pb.GetModelInfoRequest(model=name), timeout=10)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND and len(e.value.details()) < 300
        req = act_request("r0", np.zeros((64, 3), np.float32), np.zeros(9, np.float32), model=name)
        (resp,) = stub.Act(iter([req]), timeout=10)
    assert resp.status.code == grpc.StatusCode.NOT_FOUND.value[0]
    assert "m" * MAX_ECHO_CHARS + "..." in resp.status.message and len(resp.status.message) < 300


def test_plaintext_on_a_non_loopback_host_warns(tmp_path, capsys):
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("fp-serve.example")
    # The warning comes before the models load; a missing checkpoint then ends the run.
    rc = main(["--ckpt", str(tmp_path / "none.pt"), "--host", "0.0.0.0", "--port", "0", "--metrics-port", "-1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 2
    assert err[0].startswith("fp-serve: warning: --host 0.0.0.0 without --tls-cert/--tls-key")
    rc = main(["--ckpt", str(tmp_path / "none.pt"), "--port", "0", "--metrics-port", "-1"])
    assert rc == 2 and "warning" not in capsys.readouterr().err


def serves_metrics(url: str) -> bool:
    """Whether url answers with this server's metrics. A refused connection is not, and neither is
    another protocol on the port: the kernel may hand the gRPC listener on 127.0.0.1 the same port
    number that /metrics got on 127.0.0.2, and HTTP/2 frames are no HTTP/1 status line."""
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return b"flowpolicy_model_info" in r.read()
    except (urllib.error.URLError, http.client.HTTPException, ConnectionError):
        return False


def test_metrics_host_sets_where_metrics_listens(tiny_model):
    srv = start_server([tiny_model], metrics_host="127.0.0.2")  # all of 127/8 is loopback on Linux
    try:
        assert serves_metrics(f"http://127.0.0.2:{srv.metrics_port}/metrics")
        assert not serves_metrics(f"http://127.0.0.1:{srv.metrics_port}/metrics")
    finally:
        srv.stop(grace=1.0)
