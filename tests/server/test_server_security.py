"""Bearer-token auth and TLS / mTLS accept and reject as specified."""

from __future__ import annotations

import shutil

import grpc
import numpy as np
import pytest

from flowpolicy.client import PolicyClient, PolicyError, ServerUnavailable
from flowpolicy.server.auth import TokenFileError, read_tokens
from flowpolicy.server.app import ServeError, ServeOptions, server_credentials
from tests.server.serving_helpers import health_status, load_model, make_certs, start_server

OBS = (np.zeros((64, 3), np.float32), np.zeros(9, np.float32))


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot create test certificates")
    return make_certs(tmp_path_factory.mktemp("certs"))


def test_token_file_parsing(tmp_path):
    f = tmp_path / "tokens"
    f.write_text("# rotation: old and new\nold-token\n\nnew-token\n")
    assert read_tokens(f) == ["old-token", "new-token"]
    f.write_text("# nothing\n")
    with pytest.raises(TokenFileError, match="holds no token"):
        read_tokens(f)
    with pytest.raises(TokenFileError, match="no such token file"):
        read_tokens(tmp_path / "missing")


def test_bearer_token_required_except_for_health(tiny_checkpoint):
    srv = start_server([load_model(tiny_checkpoint)], auth_tokens=("s3cret", "next"))
    try:
        assert health_status(srv.address) == "SERVING"  # probes need no token
        for token in (None, "wrong", "s3cre"):
            with PolicyClient(srv.address, token=token) as c:
                with pytest.raises(PolicyError) as ei:
                    c.list_models()
                assert ei.value.code == "UNAUTHENTICATED"
                with pytest.raises(PolicyError) as ei:
                    c.session().act(*OBS)
                assert ei.value.code == "UNAUTHENTICATED" and "bearer token" in ei.value.message
        for token in ("s3cret", "next"):
            with PolicyClient(srv.address, token=token) as c:
                assert c.list_models() == ["door-open"]
                assert c.session().act(*OBS).shape == (3, 4)
        # A scheme other than Bearer is refused even with the right secret.
        with grpc.insecure_channel(srv.address) as ch:
            from flowpolicy.v1 import policy_pb2 as pb, policy_pb2_grpc as pb_grpc
            with pytest.raises(grpc.RpcError) as ei:
                pb_grpc.PolicyServiceStub(ch).ListModels(pb.ListModelsRequest(), metadata=[("authorization", "Basic s3cret")])
            assert ei.value.code() == grpc.StatusCode.UNAUTHENTICATED
    finally:
        srv.stop(grace=1)


def test_tls_accepts_trusting_clients_and_rejects_others(tiny_checkpoint, certs):
    srv = start_server([load_model(tiny_checkpoint)], tls_cert=str(certs["server"]), tls_key=str(certs["server_key"]))
    try:
        with PolicyClient(srv.address, root_certificates=str(certs["ca"])) as c:
            assert c.session().act(*OBS).shape == (3, 4)
        ca = certs["ca"].read_bytes()
        assert health_status(srv.address, credentials=grpc.ssl_channel_credentials(ca)) == "SERVING"
        with PolicyClient(srv.address, timeout_s=1.0) as c, pytest.raises(ServerUnavailable):
            c.list_models()  # plaintext to a TLS port
        with PolicyClient(srv.address, root_certificates=str(certs["other"]), timeout_s=1.0) as c, \
                pytest.raises(ServerUnavailable):
            c.list_models()  # a server certificate the client does not trust
    finally:
        srv.stop(grace=1)


def test_mtls_requires_a_client_certificate_from_the_ca(tiny_checkpoint, certs):
    srv = start_server([load_model(tiny_checkpoint)], tls_cert=str(certs["server"]), tls_key=str(certs["server_key"]),
                       tls_client_ca=str(certs["ca"]))
    try:
        with PolicyClient(srv.address, root_certificates=str(certs["ca"]), client_cert=str(certs["client"]),
                          client_key=str(certs["client_key"])) as c:
            assert c.session().act(*OBS).shape == (3, 4)
        with PolicyClient(srv.address, root_certificates=str(certs["ca"]), timeout_s=1.0) as c, \
                pytest.raises(PolicyError):
            c.list_models()  # no client certificate
        with PolicyClient(srv.address, root_certificates=str(certs["ca"]), client_cert=str(certs["other"]),
                          client_key=str(certs["other_key"]), timeout_s=1.0) as c, pytest.raises(PolicyError):
            c.list_models()  # a client certificate from another CA
    finally:
        srv.stop(grace=1)


def test_bad_tls_options_are_one_line_errors(tmp_path, certs):
    with pytest.raises(ServeError, match="needs both --tls-cert and --tls-key"):
        server_credentials(ServeOptions(tls_cert=str(certs["server"])))
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate")
    with pytest.raises(ServeError, match="not a PEM file"):
        server_credentials(ServeOptions(tls_cert=str(junk), tls_key=str(certs["server_key"])))
    with pytest.raises(ServeError, match="cannot read"):
        server_credentials(ServeOptions(tls_cert=str(tmp_path / "missing.pem"), tls_key=str(certs["server_key"])))
