"""The app factory both daemons share: ``create_app(config, kind, ...) -> FastAPI``.

The lifespan opens the store and the Zenoh session, loads the chains, runs the node's
loops, and on the way out cancels them and closes the session (a Zenoh session left open
keeps the process from exiting). Nothing is module-level, so a test can run several
daemons in one process.
"""

from __future__ import annotations

import json
import logging
import secrets
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.types import ASGIApp, Receive, Scope, Send

from alloc.bundles import block_quote
from chain.clock import LoopClock
from chain.exceptions import CorruptStore, TransportError
from chain.keys import load_or_create_signer
from chain.node import Node
from chain.store import SqliteStore
from chain.zenoh_transport import ZenohTransport
from flotilla.aio import TaskSet
from flotilla.api import controller_router, install_error_handlers
from flotilla.config import ConfigError, DaemonConfig, resolve_token
from flotilla.fleet import Fleet
from flotilla.guard import RequestGuard
from flotilla.percepts import History, Percepts

log = logging.getLogger("flotilla.daemon")
WEB = Path(__file__).resolve().parent / "web"

Setup = Callable[[FastAPI, Node, TaskSet], None]


class _PeerDefault(logging.Filter):
    """Records from libraries (uvicorn, zenoh) carry this daemon's name too."""

    def __init__(self, peer: str) -> None:
        super().__init__()
        self.peer = peer

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "peer"):
            record.peer = self.peer
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, peer, logger, msg (and the exception, if any)."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": self.formatTime(record, "%Y-%m-%dT%H:%M:%S") + f".{int(record.msecs):03d}",
            "level": record.levelname.lower(),
            "peer": getattr(record, "peer", None),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(level: str, fmt: str = "text", peer: str = "-") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(_PeerDefault(peer))
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(
            logging.Formatter("%(asctime)s %(levelname)s [%(peer)s] %(name)s: %(message)s")
        )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


ASIDE = "move {path} aside to start afresh (keep it for inspection; the key in node.key stays)"


class RefuseWhenFatal:
    """Every request is a 503 with the reason once start-up was refused (the moment
    before the server stops): nothing is served from a store that does not verify."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        fatal = getattr(scope["app"].state, "fatal", None) if scope["type"] == "http" else None
        if fatal is None:
            await self.app(scope, receive, send)
            return
        body = JSONResponse({"detail": f"this daemon did not start: {fatal}"}, status_code=503)
        await body(scope, receive, send)


def private(path: Path, mode: int) -> None:
    """Group and others lose every right to ``path`` (the keys, token and chains in it)."""
    current = path.stat().st_mode & 0o777
    if current & 0o077:
        path.chmod(mode)
        log.info("%s was mode %o, now %o", path, current, mode)


def refuse(app: FastAPI, reason: str) -> None:
    """Start-up cannot go on: say why once, serve nothing, and have the server stop
    (``serve`` then exits 2 with the reason)."""
    log.error("%s", reason)
    app.state.fatal = reason
    stop = getattr(app.state, "stop_server", None)
    if stop is not None:
        stop()


def create_app(
    config: DaemonConfig,
    kind: str,
    *,
    routers: tuple[APIRouter, ...] = (),
    setup: Setup | None = None,
    trusted_orgs: tuple[str, ...] = (),
    auto_join: bool = True,
) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        config.data_dir.mkdir(parents=True, exist_ok=True)
        private(config.data_dir, 0o700)
        try:
            app.state.api_token = resolve_token(config)
        except ConfigError as exc:
            refuse(app, str(exc))
            yield
            return
        signer = load_or_create_signer(config.name, config.data_dir)
        path = config.data_dir / "chains.sqlite3"
        try:
            store = SqliteStore(path)
        except CorruptStore as exc:
            refuse(app, f"{exc}; {ASIDE.format(path=path)}")
            yield
            return
        tls = config.zenoh.tls.zenoh_settings() if config.zenoh.tls else None
        transport = ZenohTransport(
            config.zenoh.listen,
            config.zenoh.connect,
            mode=config.zenoh.mode,
            routers=config.zenoh.routers,
            multicast=config.zenoh.multicast,
            tls=tls,
            tls_only=config.zenoh.require_tls,
            peers=config.zenoh.peers,
            lease_ms=round(config.zenoh.lease * 1000),
        )
        try:
            opened = await transport.open(stopping=getattr(app.state, "stopping", None))
        except TransportError as exc:
            store.close()
            refuse(app, str(exc))
            yield
            return
        except BaseException:
            store.close()
            raise
        if not opened:
            store.close()  # stopped while it waited for a router: nothing was started
            yield
            return
        tasks: TaskSet | None = None
        node: Node | None = None
        try:
            node = Node(
                signer=signer,
                kind=kind,
                store=store,
                transport=transport,
                clock=LoopClock(),
                random_bytes=secrets.token_bytes,
                trusted_orgs=trusted_orgs,
                auto_join=auto_join,
                lost_after_ms=int(config.lost_after * 1000),
            )
            node.engine.advise = block_quote  # a bundles chain's blocks quote their market
            tasks = TaskSet(node.log, node.metrics)
            app.state.node = node
            app.state.percepts = Percepts(node, node.metrics)
            app.state.history = History(node)
            app.state.fleet = Fleet(node)
            try:
                node.load()
            except CorruptStore as exc:
                refuse(app, f"{path}: {exc}; {ASIDE.format(path=path)}")
                yield
                return
            if setup is not None:
                setup(app, node, tasks)
            node.start()
            app.state.fleet.start()
            node.log.info(
                "%s %s up, api %s, key %s", kind, config.name, config.api, signer.public_key
            )
            yield
        finally:
            if node is not None:
                node.stop()
            if tasks is not None:
                await tasks.close()
            await transport.close()
            store.close()

    app = FastAPIOffline(  # /docs and /redoc with their scripts served here, not from a CDN
        title=f"Flotilla {kind} {config.name}",
        description="Blockchain controller and task allocation (see the README).",
        version="0.1.0",
        lifespan=lifespan,
    )
    install_error_handlers(app)
    app.add_middleware(
        RequestGuard,
        body_limit=config.api_body_limit,
        rate=config.api_rate,
        burst=config.api_burst,
    )
    app.add_middleware(RefuseWhenFatal)
    app.include_router(controller_router())
    app.mount("/static", StaticFiles(directory=WEB), name="static")

    @app.get("/", include_in_schema=False)
    async def mission_page() -> FileResponse:
        """The live mission page (read-only; it only reads the API)."""
        return FileResponse(WEB / "index.html")

    for router in routers:
        app.include_router(router)
    return app
