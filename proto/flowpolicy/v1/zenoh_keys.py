"""The zenoh wire layout of fp-serve, shared by the zenoh client and the server's zenoh transport.

Key expressions (payloads are serialized flowpolicy.v1 messages, encoding application/protobuf
with the message's full name as schema):
    flowpolicy/<model>/act?session=<id>          ActRequest -> ActResponse (errors: its status), or,
                                                 for bytes that are no ActRequest, reply_err(Status)
    flowpolicy/<model>/act?session=<id>;close    (no payload) frees the session -> ActResponse OK
    flowpolicy/<model>/info                      -> ModelInfo (`flowpolicy/*/info`: every served model)
and the zenoh configuration both sides use (peer mode, multicast scouting off unless asked for).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

PREFIX = "flowpolicy"
SESSION_PARAM = "session"
CLOSE_PARAM = "close"
SCHEME = "zenoh/"  # connect("zenoh/tcp/host:7447") gives a zenoh client; several endpoints: comma-separated


def act_key(model: str) -> str:
    return f"{PREFIX}/{model}/act"


def info_key(model: str = "*") -> str:
    return f"{PREFIX}/{model}/info"


def encoding(message: str) -> zenoh.Encoding:
    """application/protobuf with the message's full name as schema, e.g. flowpolicy.v1.ActRequest."""
    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(f"flowpolicy.v1.{message}")


def zenoh_error_line(e: BaseException) -> str:
    """A ZError's first line without the Rust wrapping and source location zenoh adds."""
    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    text = text.split(" at /", 1)[0]
    if 'msg: "' in text:  # Json5Err(Message { msg: "...", location: ... })
        text = text.split('msg: "', 1)[1].split('"', 1)[0]
    return text.strip()


def zenoh_config(*, listen: Sequence[str] = (), connect: Sequence[str] = (), multicast: bool = False,
                 config_file: str | None = None) -> zenoh.Config:
    """A peer-mode zenoh config. Without a file: multicast scouting off (unless asked for), and a
    process listens only where told. With a file, its settings stand and the endpoints given here
    are added over it. ValueError (one line) for a bad file or endpoint."""
    try:
        cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        if config_file is None:
            cfg.insert_json5("mode", '"peer"')
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
            # open() returns at once instead of waiting (up to 0.5 s) for scouted peers: callers wait
            # for the routes they need (matching status), so nothing is lost.
            cfg.insert_json5("open/return_conditions/connect_scouted", "false")
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        elif listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except zenoh.ZError as e:
        where = f"zenoh config {config_file}" if config_file else "zenoh endpoint"
        raise ValueError(f"{where}: {zenoh_error_line(e)}") from None
    return cfg


def parse_target(target: str) -> list[str]:
    """'zenoh/tcp/a:7447,tcp/b:7447' or 'tcp/a:7447' -> ['tcp/a:7447', 'tcp/b:7447']."""
    body = target[len(SCHEME):] if target.startswith(SCHEME) else target
    endpoints = [e.strip() for e in body.split(",") if e.strip()]
    if not endpoints or any("/" not in e for e in endpoints):
        raise ValueError(f"zenoh target {target!r}: expected zenoh/<protocol>/<address>, e.g. zenoh/tcp/127.0.0.1:7447")
    return endpoints
