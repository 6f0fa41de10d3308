"""Assembles a running policy server: grpc.aio server, servicer, health, reflection, TLS, auth
and the Prometheus endpoint, over an Engine of already loaded (and warmed) models.

    server = PolicyServer(models, ServeOptions(port=0, metrics_port=0))
    await server.start()            # health SERVING once this returns; server.port is bound
    ...
    await server.stop()             # NOT_SERVING, drain in-flight within options.grace, stop

With `zenoh_listen` / `zenoh_connect` set, the same engine (and batchers) also serves zenoh
queries (flowpolicy.server.zenoh_transport); the drain covers both transports.

`BackgroundServer` runs the same thing on its own event loop thread (tests, benchmarks).
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import ssl
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from flowpolicy.server.auth import BearerTokenInterceptor
from flowpolicy.server.codec import DEFAULT_MAX_REQUEST_BYTES
from flowpolicy.server.engine import BatchingOptions, Engine
from flowpolicy.server.metrics import LOOP_LAG_INTERVAL_S, ServerMetrics
from flowpolicy.server.models import ServedModel
from flowpolicy.server.servicer import PolicyServicer, add_to_server, transport_limit
from flowpolicy.v1 import policy_pb2 as pb

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name  # flowpolicy.v1.PolicyService
ADMIN_SERVICE_NAME = pb.DESCRIPTOR.services_by_name["AdminService"].full_name


class ServeError(RuntimeError):
    """A server that cannot start (bad TLS files, port in use); str() is one line."""


@dataclass(frozen=True)
class ServeOptions:
    host: str = "127.0.0.1"
    port: int = 50051            # 0 = any free port (PolicyServer.port tells which)
    metrics_port: int = 9090     # 0 = any free port; -1 = no /metrics endpoint
    metrics_host: str | None = None  # where /metrics listens; None = as host
    batching: BatchingOptions = BatchingOptions()
    grace: float = 10.0          # seconds to answer in-flight requests on shutdown
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_client_ca: str | None = None  # require and verify client certificates (mTLS)
    auth_tokens: tuple[str, ...] = ()
    # GOAWAY after this long (gRPC adds +-10% jitter): clients re-resolve DNS and reach new pods.
    # Streams already open finish on the old connection (no grace limit). 0 = connections live on.
    max_connection_age_s: float = 300.0
    zenoh_listen: tuple[str, ...] = ()   # zenoh endpoints to listen on, e.g. ("tcp/0.0.0.0:7447",)
    zenoh_connect: tuple[str, ...] = ()  # zenoh routers / peers to connect to
    zenoh_config: str | None = None      # a zenoh JSON5 config file (auth, TLS, scouting, ...)
    # Largest ActRequest served; larger ones get INVALID_ARGUMENT in their stream (servicer docstring).
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES
    admin_tokens: tuple[str, ...] = ()   # AdminService is served only with these (its own tokens)
    models_dir: str | None = None        # followed while serving (server/models_dir.py)
    models_poll_s: float = 1.0
    record_dir: str | None = None        # episodes recorded here (server/recorder.py)
    record_max_bytes: int = 10 * 2**30

    @property
    def zenoh(self) -> bool:
        return bool(self.zenoh_listen or self.zenoh_connect or self.zenoh_config)


def _read_pem(path: str, what: str) -> bytes:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ServeError(f"{what} {path}: cannot read ({e.strerror or type(e).__name__})") from None
    if b"-----BEGIN" not in data:
        raise ServeError(f"{what} {path}: not a PEM file")
    return data


def _encrypted_key(*_args) -> bytes:
    raise ServeError("--tls-key: the key is encrypted; fp-serve needs an unencrypted PEM key")


def _check_tls_files(opts: ServeOptions) -> None:
    """Parse the certificate, the key and the CA with OpenSSL and check that the key belongs to the
    certificate; gRPC itself would only fail at bind time, after the models have loaded, and name
    neither file."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        ctx.load_cert_chain(opts.tls_cert, opts.tls_key, password=_encrypted_key)
    except ssl.SSLError as e:
        if e.reason == "KEY_VALUES_MISMATCH":
            raise ServeError(f"--tls-key {opts.tls_key} does not match the certificate in --tls-cert "
                             f"{opts.tls_cert}") from None
        raise ServeError(f"--tls-cert {opts.tls_cert} / --tls-key {opts.tls_key}: not a valid PEM "
                         f"certificate and private key ({e.reason or e.strerror})") from None
    if opts.tls_client_ca:
        try:
            ctx.load_verify_locations(cafile=opts.tls_client_ca)
        except ssl.SSLError as e:
            raise ServeError(f"--tls-client-ca {opts.tls_client_ca}: not a valid PEM CA bundle "
                             f"({e.reason or e.strerror})") from None


def server_credentials(opts: ServeOptions) -> grpc.ServerCredentials | None:
    """The TLS credentials of `opts` (None without TLS); ServeError (one line) for bad files."""
    if not (opts.tls_cert or opts.tls_key or opts.tls_client_ca):
        return None
    if not (opts.tls_cert and opts.tls_key):
        raise ServeError("TLS needs both --tls-cert and --tls-key")
    cert = _read_pem(opts.tls_cert, "--tls-cert")
    key = _read_pem(opts.tls_key, "--tls-key")
    ca = _read_pem(opts.tls_client_ca, "--tls-client-ca") if opts.tls_client_ca else None
    _check_tls_files(opts)
    return grpc.ssl_server_credentials([(key, cert)], root_certificates=ca, require_client_auth=ca is not None)


def is_loopback(host: str) -> bool:
    """True for 'localhost' and loopback addresses: a listener other machines cannot reach."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a name: it may resolve to any interface


async def watch_loop_lag(observe, interval_s: float) -> None:
    """Until cancelled: sleep `interval_s` on the running loop and observe(seconds it woke up late).
    A saturated loop runs every timer late by about as much (deadline answers included)."""
    loop = asyncio.get_running_loop()
    while True:
        due = loop.time() + interval_s
        await asyncio.sleep(interval_s)
        observe(max(0.0, loop.time() - due))


class PolicyServer:
    def __init__(self, models: Mapping[str, ServedModel], options: ServeOptions = ServeOptions(), *,
                 loader=None, loaded_from_dir: Mapping[str, tuple] | None = None):
        """loader(path, name) -> ServedModel: how --models-dir and AdminService load while serving."""
        self.options = options
        self.models = dict(models)
        self.loader, self.loaded_from_dir = loader, dict(loaded_from_dir or {})
        self.recorder = None
        self.models_dir = None  # server/models_dir.py ModelsDir when following a directory
        self.metrics = ServerMetrics()
        self.port: int | None = None
        self.metrics_port: int | None = None
        self.engine: Engine | None = None
        self._server: grpc.aio.Server | None = None
        self._health: health.aio.HealthServicer | None = None
        self.servicer: PolicyServicer | None = None
        self.zenoh = None  # flowpolicy.server.zenoh_transport.ZenohTransport when serving zenoh
        self._lag_probe: asyncio.Task | None = None

    async def start(self) -> None:
        opts = self.options
        creds = server_credentials(opts)  # before binding anything: bad files fail fast
        if opts.record_dir:
            from flowpolicy.server.recorder import EpisodeRecorder
            self.recorder = EpisodeRecorder(Path(opts.record_dir), opts.record_max_bytes)
        self.engine = Engine(self.models, opts.batching, self.metrics, self.recorder)
        self.servicer = PolicyServicer(self.engine, self.metrics, opts.max_request_bytes)
        admin = {ADMIN_SERVICE_NAME: list(opts.admin_tokens)} if opts.admin_tokens else None
        interceptors = ([BearerTokenInterceptor(list(opts.auth_tokens), admin)]
                        if opts.auth_tokens or opts.admin_tokens else [])
        server_options = [
            ("grpc.so_reuseport", 0),  # a second server on a taken port must fail, not share it
            ("grpc.keepalive_time_ms", 30_000),  # find clients that vanished without closing TCP
            ("grpc.keepalive_timeout_ms", 10_000),
            ("grpc.http2.min_ping_interval_without_data_ms", 5_000),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.max_receive_message_length", transport_limit(opts.max_request_bytes)),
        ]
        if opts.max_connection_age_s > 0:
            # No max_connection_age_grace_ms: its default is unlimited, so running episodes are never cut.
            server_options.append(("grpc.max_connection_age_ms", max(1, int(opts.max_connection_age_s * 1e3))))
        self._server = grpc.aio.server(interceptors=interceptors, options=server_options)
        add_to_server(self.servicer, self._server, opts.max_request_bytes)
        if opts.admin_tokens:
            from flowpolicy.server.admin import AdminServicer, add_admin_to_server
            add_admin_to_server(AdminServicer(self.engine, self.loader, self.metrics), self._server)
        self._health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self._health, self._server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self._server)
        addr = f"{opts.host}:{opts.port}"
        try:
            port = (self._server.add_secure_port(addr, creds) if creds
                    else self._server.add_insecure_port(addr))
        except RuntimeError:
            port = 0
        if not port:
            raise ServeError(f"cannot listen on {addr} (address in use or not available)")
        self.port = port
        self.engine.start()
        await self._server.start()
        try:
            if opts.metrics_port >= 0:
                metrics_host = opts.metrics_host or opts.host
                try:
                    self.metrics_port = self.metrics.serve_http(metrics_host, opts.metrics_port)
                except OSError as e:
                    raise ServeError(f"cannot serve /metrics on {metrics_host}:{opts.metrics_port} "
                                     f"({e.strerror})") from None
            if opts.zenoh:
                from flowpolicy.server import zenoh_transport
                try:
                    self.zenoh = await zenoh_transport.start(
                        self.engine, self.metrics, opts.zenoh_listen, connect=opts.zenoh_connect,
                        config_file=opts.zenoh_config, max_request_bytes=opts.max_request_bytes)
                except zenoh_transport.ZenohStartError as e:
                    raise ServeError(str(e)) from None
        except BaseException:
            await self._server.stop(0)
            self.engine.stop()
            self.metrics.close()
            raise
        if opts.models_dir:
            from flowpolicy.server.models_dir import ModelsDir
            self.models_dir = ModelsDir(Path(opts.models_dir), self.engine, self.loader, metrics=self.metrics,
                                        poll_s=opts.models_poll_s)
            self.models_dir.watch(self.loaded_from_dir)
        self._lag_probe = asyncio.create_task(watch_loop_lag(self.metrics.loop_lag.observe, LOOP_LAG_INTERVAL_S))
        for service in ("", SERVICE_NAME):
            await self._health.set(service, health_pb2.HealthCheckResponse.SERVING)
        log.info("serving %s on %s:%d", ", ".join(self.models), opts.host, self.port)

    async def stop(self, grace: float | None = None) -> bool:
        """Drain then stop; True if every in-flight request was answered within the grace period."""
        grace = self.options.grace if grace is None else grace
        if self._server is None:
            return True
        t0 = time.monotonic()
        await self._health.enter_graceful_shutdown()  # NOT_SERVING for every service, watchers told
        if self.models_dir is not None:
            await self.models_dir.close()
        self.engine.begin_drain()
        self.servicer.begin_drain()
        drained = await self.engine.wait_idle(grace)  # zenoh queries go through the engine too
        if self.zenoh is not None:
            await self.zenoh.close(max(0.5, grace - (time.monotonic() - t0)))
            self.zenoh = None
        await self._server.stop(max(0.0, grace - (time.monotonic() - t0)))
        if self._lag_probe is not None:
            self._lag_probe.cancel()
            self._lag_probe = None
        self.engine.stop()
        if self.recorder is not None:
            self.recorder.close()
        self.metrics.close()
        self._server = None
        return drained

    async def wait_for_termination(self) -> None:
        if self._server is not None:
            await self._server.wait_for_termination()


class BackgroundServer:
    """A PolicyServer on its own event-loop thread: `with BackgroundServer(models, opts) as s:`."""

    def __init__(self, models: Mapping[str, ServedModel], options: ServeOptions = ServeOptions(), **kw):
        self.server = PolicyServer(models, options, **kw)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="policy-server", daemon=True)

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def address(self) -> str:
        return f"{self.server.options.host}:{self.server.port}"

    @property
    def metrics_port(self) -> int | None:
        return self.server.metrics_port

    def start(self) -> "BackgroundServer":
        self._thread.start()
        try:
            asyncio.run_coroutine_threadsafe(self.server.start(), self._loop).result(60)
        except BaseException:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)
            raise
        return self

    def stop(self, grace: float | None = None) -> bool:
        try:
            return asyncio.run_coroutine_threadsafe(self.server.stop(grace), self._loop).result(120)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop(grace=1.0)
