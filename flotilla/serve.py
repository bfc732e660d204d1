"""Command lines of the two daemons: flags over env over the TOML file, then uvicorn."""

from __future__ import annotations

import argparse
import errno
import socket
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import uvicorn
from fastapi import FastAPI

from flotilla.config import ZENOH_MODES, ConfigError, DaemonConfig, ZenohConfig, load_config
from flotilla.daemon import configure_logging

C = TypeVar("C", bound=DaemonConfig)


def common_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--config", type=Path, help="TOML configuration file")
    p.add_argument("--name", help="unique daemon name [A-Za-z0-9_-]{1,64}")
    p.add_argument("--data-dir", help="directory for keys, the chain store and the API token")
    p.add_argument("--api", help="REST API host:port")
    p.add_argument("--zenoh-listen", action="append", help="Zenoh endpoint to listen on")
    p.add_argument("--zenoh-connect", action="append", help="Zenoh endpoint to connect to")
    p.add_argument(
        "--zenoh-mode",
        choices=ZENOH_MODES,
        help="peer: on the mesh; router: a peer relaying for clients; client: linked to one "
        "router of --zenoh-connect at a time",
    )
    p.add_argument(
        "--api-token",
        help="bearer token (shows in the process list: prefer FLOTILLA_API_TOKEN or "
        "--api-token-file; else one is generated into <data-dir>/api_token)",
    )
    p.add_argument("--api-token-file", help="read the bearer token from this file")
    p.add_argument("--api-body-limit", type=int, help="largest request body in bytes")
    p.add_argument("--api-rate", type=float, help="changing calls a second per client, 0: no limit")
    p.add_argument("--api-burst", type=int, help="changing calls a client may make at once")
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.add_argument("--log-format", choices=["text", "json"], help="json: one object per line")
    p.add_argument(
        "--lost-after",
        type=float,
        help="seconds without a sign of a robot before this validator reports it",
    )
    return p


def overrides_of(args: argparse.Namespace, extra: Sequence[str] = ()) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in (
        "name", "data_dir", "api", "api_token", "api_token_file", "api_body_limit", "api_rate",
        "api_burst", "log_level", "log_format", "lost_after", *extra
    ):  # fmt: skip
        value = getattr(args, key, None)
        if value is not None:
            out[key] = value
    zenoh = {}
    if args.zenoh_listen:
        zenoh["listen"] = args.zenoh_listen
    if args.zenoh_connect:
        zenoh["connect"] = args.zenoh_connect
    if args.zenoh_mode:
        zenoh["mode"] = args.zenoh_mode
    if zenoh:
        out["zenoh"] = zenoh
    return out


def bind_api(host: str, port: int) -> socket.socket:
    """The API's listening socket, bound as uvicorn binds it (IPv6 when the host has a
    colon, else IPv4, so ``localhost`` is 127.0.0.1; SO_REUSEADDR: a restart does not wait
    for the last run's connections to time out)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def describe_sources(parser: argparse.ArgumentParser, cls: type[DaemonConfig]) -> None:
    """Each flag's help ends with its environment variable and its default (the config
    model's), so ``--help`` says every way to set it and what it is when unset."""
    zenoh_fields = ZenohConfig.model_fields
    for action in parser._actions:
        dest = action.dest
        if dest.startswith("zenoh_") and dest[6:] in zenoh_fields:
            field, env = zenoh_fields[dest[6:]], f"FLOTILLA_{dest.upper()}"
        elif dest in cls.model_fields:
            field, env = cls.model_fields[dest], f"FLOTILLA_{dest.upper()}"
        else:
            continue
        default = field.get_default(call_default_factory=True)
        said = "" if default in (None, [], "") or field.is_required() else f"; default {default}"
        if isinstance(default, tuple):
            said = "; default " + ",".join(f"{v:g}" for v in default)
        action.help = f"{action.help or ''} [env {env}{said}]".strip()


def serve(
    cls: type[C],
    parser: argparse.ArgumentParser,
    make_app: Callable[[C], FastAPI],
    argv: Sequence[str] | None,
    extra: Sequence[str] = (),
    convert: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> int:
    describe_sources(parser, cls)
    args = parser.parse_args(argv)
    try:
        overrides = overrides_of(args, extra)
        if convert is not None:
            overrides = convert(overrides)
        config = load_config(cls, args.config, overrides=overrides)
    except (ConfigError, ValueError) as exc:
        print(f"{parser.prog}: {exc}", file=sys.stderr)
        return 2
    try:  # bound before anything starts: a daemon that cannot serve says so, and only that
        sock = bind_api(config.host, config.port)
    except OSError as exc:
        hint = (
            "another daemon (or an earlier run of this one) holds it; stop it or choose"
            " another --api"
            if exc.errno == errno.EADDRINUSE
            else "choose another --api"
        )
        reason = exc.strerror or str(exc)
        print(f"{parser.prog}: the API address {config.api} cannot be used ({reason}): {hint}",
              file=sys.stderr)  # fmt: skip
        return 2
    configure_logging(config.log_level, config.log_format, config.name)
    app = make_app(config)
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            host=config.host,
            port=config.port,
            log_level="warning" if config.log_level == "info" else config.log_level,
            lifespan="on",
            timeout_graceful_shutdown=3,
        )
    )
    app.state.stop_server = lambda: setattr(server, "should_exit", True)
    app.state.stopping = lambda: server.should_exit  # a signal came during start-up
    with sock:
        server.run(sockets=[sock])
    fatal = getattr(app.state, "fatal", None)
    if fatal is not None:
        print(f"{parser.prog}: {fatal}", file=sys.stderr)
        return 2
    return 0 if server.started else 1
