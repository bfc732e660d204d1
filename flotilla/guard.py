"""What a request must pass before the API does any work for it (an ASGI middleware).

A call that changes something (any method but GET, HEAD and OPTIONS) is, in this order:

1. authenticated (``Authorization: Bearer <token>``, compared in constant time as bytes,
   so a token in any encoding is a 401, never an error), before the body is read; wrong
   tokens are rate-limited per client address in a bucket of their own, so guessing is
   slow and a stranger's flood never uses up the operator's calls;
2. rate-limited per client address (a token bucket: ``api_rate`` calls a second, bursts of
   ``api_burst``): over it, 429 with ``Retry-After``;
3. limited in size (``api_body_limit`` bytes): a declared ``Content-Length`` over the limit
   is refused at once, and a body without one is counted while it streams in and refused
   the moment it passes the limit (413). Only a body within the limit reaches the app.

Every refusal is a JSON ``{"detail": reason}`` and counted in the node's metrics
(``api-rate-limited``, ``api-unauthorized``, ``api-too-large``). Reads stay open to all
(SPEC §5) and are not limited here.
"""

from __future__ import annotations

import math
import secrets
import time
from collections import Counter, OrderedDict
from collections.abc import Callable

from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
UNAUTHORIZED = "missing or wrong bearer token (Authorization: Bearer <token>)"
MAX_CLIENTS = 10_000  # buckets kept; the least recently seen go first


def token_matches(header: bytes, expected: str) -> bool:
    """``header`` is ``Bearer <expected>`` (scheme in any case), compared in constant time."""
    scheme, _, token = header.partition(b" ")
    return scheme.lower() == b"bearer" and secrets.compare_digest(token.strip(), expected.encode())


class RateLimiter:
    """One token bucket per client: ``rate`` a second, holding at most ``burst``."""

    def __init__(
        self, rate: float, burst: int, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def take(self, client: str) -> float:
        """0 when ``client`` may go on, else the seconds until it may."""
        now = self.clock()
        tokens, last = self.buckets.pop(client, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - last) * self.rate)
        wait = 0.0
        if tokens >= 1:
            tokens -= 1
        else:
            wait = (1 - tokens) / self.rate
        self.buckets[client] = (tokens, now)
        while len(self.buckets) > MAX_CLIENTS:
            self.buckets.popitem(last=False)
        return wait


class _TooLarge(Exception):
    pass


class _Gone(Exception):
    pass


class RequestGuard:
    def __init__(
        self,
        app: ASGIApp,
        *,
        body_limit: int,
        rate: float,
        burst: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.app = app
        self.body_limit = body_limit
        self.limiter = RateLimiter(rate, burst, clock) if rate > 0 else None
        self.guesses = RateLimiter(rate, burst, clock) if rate > 0 else None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in SAFE_METHODS:
            await self.app(scope, receive, send)
            return
        state = scope["app"].state
        node = getattr(state, "node", None)
        metrics: Counter[str] = node.metrics if node is not None else Counter()
        client = scope["client"][0] if scope.get("client") else "-"
        headers = dict(scope["headers"])
        expected: str | None = getattr(state, "api_token", None)
        authorized = expected is not None and token_matches(
            headers.get(b"authorization", b""), expected
        )
        bucket = self.limiter if authorized else self.guesses
        wait = bucket.take(client) if bucket is not None else 0.0
        if wait > 0:
            metrics["api-rate-limited"] += 1
            retry = str(math.ceil(wait))
            what = "requests" if authorized else "requests with a wrong token"
            await _refuse(scope, receive, send, 429, f"too many {what} from {client}; "
                          f"retry in {retry} s", {"Retry-After": retry})  # fmt: skip
            return
        if not authorized:
            metrics["api-unauthorized"] += 1
            await _refuse(scope, receive, send, 401, UNAUTHORIZED, {"WWW-Authenticate": "Bearer"})
            return
        too_large = f"request body over the limit of {self.body_limit} bytes"
        declared = headers.get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.body_limit:
            metrics["api-too-large"] += 1
            await _refuse(scope, receive, send, 413, too_large)
            return
        try:
            body = await self._read(receive)
        except _TooLarge:
            metrics["api-too-large"] += 1
            await _refuse(scope, receive, send, 413, too_large)
            return
        except _Gone:
            return
        await self.app(scope, _replay(body, receive), send)

    async def _read(self, receive: Receive) -> bytes:
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                raise _Gone  # the client went away: nothing to answer
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.body_limit:
                raise _TooLarge
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replayed() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()  # after the body: the disconnect, when it comes

    return replayed


async def _refuse(
    scope: Scope,
    receive: Receive,
    send: Send,
    status: int,
    reason: str,
    headers: dict[str, str] | None = None,
) -> None:
    response = JSONResponse({"detail": reason}, status_code=status, headers=headers)
    # The connection closes after a refusal: the rest of an unread body is not waited for.
    response.headers["Connection"] = "close"
    await response(scope, receive, send)
