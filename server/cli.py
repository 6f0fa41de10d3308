"""fp-serve: serve FlowPolicy checkpoints over gRPC with dynamic batching.

    fp-serve --ckpt door.pt --ckpt runs/assembly.pt=assembly --port 50051 --metrics-port 9090

Every checkpoint is loaded, validated and warmed up before health reports SERVING; a bad path
or file is one line on stderr and exit code 2. SIGTERM / SIGINT: health NOT_SERVING, in-flight
requests answered within --grace seconds, exit 0 (a second signal stops at once).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from flowpolicy.server.app import PolicyServer, ServeError, ServeOptions, is_loopback
from flowpolicy.server.auth import TokenFileError, read_tokens
from flowpolicy.server.codec import DEFAULT_MAX_REQUEST_BYTES
from flowpolicy.server.engine import BatchingOptions
from flowpolicy.policy.precision_gate import DEFAULT_TOLERANCE
from flowpolicy.server.models import BACKENDS
from flowpolicy.server.registry import MODEL_NAME
from flowpolicy.user_errors import fail

log = logging.getLogger("fp-serve")
MAX_REQUEST_BYTES_LIMIT = 1 << 30  # the transport limit above it must stay within gRPC's int32


class UsageError(Exception):
    """A user error at startup: printed as one line, exit code 2."""


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _non_negative_float(text: str) -> float:
    v = float(text)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _positive_float(text: str) -> float:
    v = float(text)
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-serve", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", action="append", default=[], metavar="PATH[=NAME]",
                   help="checkpoint to serve (repeatable); the model name defaults to the file stem")
    p.add_argument("--models-dir", metavar="DIR",
                   help="also serve every NAME.pt in DIR and follow it while serving: a new or changed file is "
                        "loaded and serves new episodes, a removed one drains (write files elsewhere, then "
                        "rename them into DIR)")
    p.add_argument("--models-poll-s", type=_non_negative_float, default=1.0, help="seconds between looks at --models-dir")
    p.add_argument("--record", metavar="DIR", help="record every finished episode (observations, served actions, "
                   "timings, model version) as a DP3 zarr in DIR; fp-train --data DIR trains on it (off by default)")
    p.add_argument("--record-max-gb", type=_non_negative_float, default=10.0,
                   help="bound on --record DIR: the oldest episodes are deleted beyond it (default 10)")
    p.add_argument("--admin-token-file", help="serve AdminService (load / unload / pin models by RPC), guarded by "
                   "these bearer tokens, one per line, separate from --auth-token-file's")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0 for all interfaces)")
    p.add_argument("--port", type=int, default=50051, help="gRPC port; 0 picks a free one (printed)")
    p.add_argument("--metrics-port", type=int, default=9090, help="Prometheus /metrics port; 0 = pick, -1 = off")
    p.add_argument("--metrics-host", help="address /metrics listens on (default: as --host)")
    p.add_argument("--max-request-bytes", type=_positive_int, default=DEFAULT_MAX_REQUEST_BYTES,
                   help="largest serialized ActRequest accepted; a larger one is answered INVALID_ARGUMENT on "
                        "its stream, which goes on serving (default 64 MiB, the Python client's limit)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--backend", default="auto", choices=BACKENDS,
                   help="auto (default): onnx on the CPU, folded on a GPU; onnx: the folded policy in ONNX Runtime "
                   "(CPU); folded: convolutions reduced to their live taps for the horizon (exact, faster); "
                   "eager: as trained; bf16 / int8: low precision in OpenVINO (CPU; pip install "
                   "'flowpolicy-serving[lowp]'), served only if its actions pass the accuracy gate against fp32, "
                   "onnx fp32 otherwise")
    p.add_argument("--gate-tolerance", type=_positive_float, default=DEFAULT_TOLERANCE,
                   help="largest action difference from fp32 a bf16 / int8 backend may show, in normalized action "
                        f"units (each dimension's training range is [-1, 1]; default {DEFAULT_TOLERANCE})")
    p.add_argument("--gate-data", help="DP3-format dataset (zarr, or a directory of them: the training demos or "
                   "an --record directory) whose observations the gate uses (default: synthetic ones within the "
                   "training ranges)")
    p.add_argument("--threads", type=_positive_int, help="torch intra-op threads for CPU inference "
                   "(default: torch's choice, one per core)")
    p.add_argument("--max-batch-size", type=_positive_int, default=32)
    p.add_argument("--max-delay-ms", type=_non_negative_float, default=2.0,
                   help="longest wait for a batch to fill under load (a lone request at idle goes at once)")
    p.add_argument("--max-queue", type=_positive_int, default=256,
                   help="queued requests per model before RESOURCE_EXHAUSTED")
    p.add_argument("--inline-max-ms", type=_non_negative_float, default=0.0,
                   help="a lone request at an idle model runs on the event loop, without a thread hand-off, "
                        "when a pass of one takes at most this long (0 = always on the batcher thread)")
    p.add_argument("--gil-switch-ms", type=_positive_float, default=0.5,
                   help="Python's thread switch interval (sys.setswitchinterval; the interpreter's own default is "
                        "5 ms): how long a batcher thread may wait for a busy event loop to hand over the "
                        "interpreter lock (default 0.5; docs/serving.md, Overload)")
    p.add_argument("--grace", type=_non_negative_float, default=10.0, help="seconds to drain on SIGTERM")
    p.add_argument("--tls-cert", help="PEM server certificate (enables TLS)")
    p.add_argument("--tls-key", help="PEM private key of --tls-cert")
    p.add_argument("--tls-client-ca", help="PEM CA bundle: require client certificates signed by it (mTLS)")
    p.add_argument("--auth-token-file", help="require 'authorization: Bearer <token>' (one token per line)")
    p.add_argument("--max-connection-age-s", type=_non_negative_float, default=300.0,
                   help="GOAWAY a client connection after this long so clients re-resolve and find new "
                        "replicas; open streams finish first (0 = off)")
    p.add_argument("--zenoh-listen", metavar="ENDPOINT", action="append", default=[],
                   help="also serve over zenoh, listening here, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append", default=[],
                   help="zenoh router or peer to connect to, e.g. tcp/zenohd:7447 (repeatable)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="zenoh JSON5 config (authentication, TLS, scouting); without it multicast scouting is off")
    p.add_argument("--ready-file", help='write {"port": .., "metrics_port": ..} here once serving')
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def parse_ckpt_arg(arg: str) -> tuple[Path, str]:
    """'path' or 'path=name' -> (path, name); a '=' suffix counts as a name only if it looks like one."""
    path, sep, name = arg.rpartition("=")
    if sep and path and MODEL_NAME.match(name):
        return Path(path), name
    p = Path(arg)
    return p, p.stem


def load_one(path: Path, name: str, *, device: str, max_batch_size: int, backend: str = "auto", **gate):
    """Load, validate and warm one checkpoint -> ServedModel (CheckpointError / ValueError / RuntimeError:
    one line). Also the loader of --models-dir and the AdminService, which load while serving."""
    from flowpolicy.server.models import ServedModel

    t0 = time.monotonic()
    model = ServedModel.load(path, name=name, device=device, max_batch_size=max_batch_size, backend=backend, **gate)
    load_s = time.monotonic() - t0
    warm_s = model.warm_up()
    d = model.description
    # Where a load's time goes (read and validate, build the backend, warm up): what a hot reload waits for.
    log.info("loaded %s: %s %s, %d points, state %d, action %d x %d, version %s, backend %s (%s), "
             "load %.2fs, warm-up %.2fs", name, d.method, d.task or "-", d.n_points, d.state_dim, d.executed_steps,
             d.action_dim, d.version, model.backend, d.precision, load_s, warm_s)
    return model


def load_models(ckpts: list[str], loader, models_dir: str | None = None) -> tuple[dict, dict]:
    """-> ({name: ServedModel}, {name: file signature} of those from models_dir). A bad --ckpt is a UsageError (one
    line); a bad file in the models directory is skipped with one log line (it is retried once changed)."""
    from flowpolicy.policy.checkpoint import CheckpointError
    from flowpolicy.server.models_dir import checkpoint_files, signature

    wanted: dict[str, tuple[str, Path]] = {}
    for arg in ckpts:  # cheap checks of every argument before the (slow) loading
        path, name = parse_ckpt_arg(arg)
        if not MODEL_NAME.match(name):
            raise UsageError(f"--ckpt {arg}: model name {name!r} must match {MODEL_NAME.pattern} (use PATH=NAME)")
        if name in wanted:
            raise UsageError(f"--ckpt {arg}: a model named {name!r} is already served (use PATH=NAME)")
        if not path.is_file():
            raise UsageError(f"--ckpt {arg}: no such checkpoint file: {path}")
        wanted[name] = (arg, path)
    from_dir = checkpoint_files(Path(models_dir)) if models_dir else {}
    for name in set(from_dir) & set(wanted):
        raise UsageError(f"--ckpt: a model named {name!r} is also in --models-dir {models_dir}")
    models = {}
    for name, (arg, path) in wanted.items():
        try:
            models[name] = loader(path, name)
        except CheckpointError as e:
            raise UsageError(f"--ckpt {arg}: {e}") from None
        except (ValueError, RuntimeError) as e:
            raise UsageError(f"--ckpt {arg}: cannot run this checkpoint: {str(e).splitlines()[0]}") from None
    loaded_from_dir = {}
    for name, path in from_dir.items():
        try:
            seen = signature(path)  # before reading: a file replaced meanwhile is loaded again by the watcher
            models[name] = loader(path, name)
            loaded_from_dir[name] = seen
        except (CheckpointError, ValueError, RuntimeError) as e:
            log.error("models dir: refused %s: %s", path.name, str(e).splitlines()[0])
    return models, loaded_from_dir


def _write_ready(path: str, port: int, metrics_port: int | None) -> None:
    tmp = Path(path + ".tmp")
    tmp.write_text(json.dumps({"port": port, "metrics_port": metrics_port}))
    os.replace(tmp, path)  # atomic: a waiting test never reads half a file


async def serve(models: dict, opts: ServeOptions, args: argparse.Namespace, loader=None,
                from_dir: dict | None = None) -> None:
    # With zenoh endpoints in opts, start() also opens the zenoh transport over the same engine
    # (and so the same batchers), and stop() drains both.
    server = PolicyServer(models, opts, loader=loader, loaded_from_dir=from_dir)
    await server.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    signals = 0

    def on_signal(sig: int) -> None:
        nonlocal signals
        signals += 1
        if signals > 1:  # second signal: stop without waiting
            log.warning("second %s: stopping now", signal.Signals(sig).name)
            os._exit(1)
        log.info("%s: draining (grace %.1fs)", signal.Signals(sig).name, opts.grace)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal, sig)
    metrics_host = opts.metrics_host or opts.host
    metrics = f", metrics on {metrics_host}:{server.metrics_port}/metrics" if server.metrics_port else ""
    zenoh = f", zenoh on {' '.join(opts.zenoh_listen or opts.zenoh_connect)}" if opts.zenoh else ""
    watched = f", following {opts.models_dir}" if opts.models_dir else ""
    served = ", ".join(models) or "no model yet"
    print(f"fp-serve: serving {served} on {opts.host}:{server.port}{metrics}{zenoh}{watched}", flush=True)
    if args.ready_file:
        _write_ready(args.ready_file, server.port, server.metrics_port)
    try:
        await stop.wait()
    finally:
        if args.ready_file:
            Path(args.ready_file).unlink(missing_ok=True)
        drained = await server.stop(opts.grace)
        log.info("stopped (%s)", "all in-flight requests answered" if drained else "grace period ran out")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    try:
        if not 0 <= args.port <= 65535:
            raise UsageError(f"--port {args.port}: expected 0..65535")
        if not -1 <= args.metrics_port <= 65535:
            raise UsageError(f"--metrics-port {args.metrics_port}: expected -1..65535")
        zenoh = bool(args.zenoh_listen or args.zenoh_connect or args.zenoh_config)
        if zenoh:
            import importlib.util
            if importlib.util.find_spec("zenoh") is None:
                raise UsageError("--zenoh-listen: this build has no zenoh transport (pip install eclipse-zenoh)")
            if args.zenoh_config and not Path(args.zenoh_config).is_file():
                raise UsageError(f"--zenoh-config {args.zenoh_config}: no such file")
            if args.auth_token_file and not args.zenoh_config:
                # Bearer tokens guard gRPC only: zenoh would be an open side door.
                raise UsageError("--auth-token-file does not guard the zenoh transport; secure zenoh with "
                                 "its own authentication or access control in --zenoh-config")
        if args.max_request_bytes > MAX_REQUEST_BYTES_LIMIT:
            raise UsageError(f"--max-request-bytes {args.max_request_bytes}: at most {MAX_REQUEST_BYTES_LIMIT} "
                             "(1 GiB)")
        tokens = tuple(read_tokens(args.auth_token_file)) if args.auth_token_file else ()
        admin_tokens = tuple(read_tokens(args.admin_token_file)) if args.admin_token_file else ()
        if set(admin_tokens) & set(tokens):
            raise UsageError("--admin-token-file shares a token with --auth-token-file: a robot's token must "
                             "not be able to change models")
        opts = ServeOptions(
            host=args.host, port=args.port, metrics_port=args.metrics_port, metrics_host=args.metrics_host,
            max_request_bytes=args.max_request_bytes,
            batching=BatchingOptions(args.max_batch_size, args.max_delay_ms / 1e3, args.max_queue,
                                     args.inline_max_ms / 1e3),
            grace=args.grace, tls_cert=args.tls_cert, tls_key=args.tls_key, tls_client_ca=args.tls_client_ca,
            auth_tokens=tokens, max_connection_age_s=args.max_connection_age_s,
            zenoh_listen=tuple(args.zenoh_listen), zenoh_connect=tuple(args.zenoh_connect),
            zenoh_config=args.zenoh_config, admin_tokens=admin_tokens, models_dir=args.models_dir,
            models_poll_s=args.models_poll_s, record_dir=args.record,
            record_max_bytes=int(args.record_max_gb * 2**30))
        if zenoh:
            from flowpolicy.v1.zenoh_keys import zenoh_config
            try:  # bad endpoints or config file: one line, before the (slow) model loading
                zenoh_config(listen=opts.zenoh_listen, connect=opts.zenoh_connect, config_file=opts.zenoh_config)
            except ValueError as e:
                raise UsageError(str(e)) from None
        from flowpolicy.server.app import server_credentials
        server_credentials(opts)  # parse the TLS files, key against certificate, before the (slow) model loading
        if not args.tls_cert and not is_loopback(args.host):
            print(f"fp-serve: warning: --host {args.host} without --tls-cert/--tls-key: requests, answers and "
                  "bearer tokens cross the network unencrypted", file=sys.stderr, flush=True)
        sys.setswitchinterval(args.gil_switch_ms / 1e3)
        if args.threads:
            # One process per machine is the usual deployment; on a shared host, oversubscribed OpenMP
            # threads spin against each other and latency collapses, so the count is a deliberate flag.
            import torch
            torch.set_num_threads(args.threads)
        if not args.ckpt and not args.models_dir:
            raise UsageError("give --ckpt PATH (repeatable) or --models-dir DIR")
        if args.models_dir and not Path(args.models_dir).is_dir():
            raise UsageError(f"--models-dir {args.models_dir}: no such directory")
        from flowpolicy.server.models import resolve_device
        try:
            device = resolve_device(args.device)
        except ValueError as e:
            raise UsageError(str(e)) from None
        loader = functools.partial(load_one, device=device, max_batch_size=args.max_batch_size, backend=args.backend,
                                   gate_tolerance=args.gate_tolerance, gate_data=args.gate_data)
        models, from_dir = load_models(args.ckpt, loader, args.models_dir)
        asyncio.run(serve(models, opts, args, loader, from_dir))
    except (UsageError, TokenFileError, ServeError) as e:
        return fail("fp-serve", str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
