"""The paper's notation for transactions, parsed into JSON payloads.

    role(mapper, [fly, camera])                 -> {"kind": "role", ...}
    region(regionA, [0, 0])                     -> {"kind": "region", ...}   (Flotilla's addition)
    task(t1, collectWater, regionA, collector)  -> {"kind": "task", ...}     (optional 5th: reward)
    bid(t1, 5, USV1)                            -> {"kind": "bid", ...}
    withdraw(t2, UAV2)                          -> {"kind": "withdraw", ...}

Grammar: ``term := atom "(" [arg ("," arg)*] ")"``, ``arg := atom | number | list``,
``list := "[" [arg ("," arg)*] "]"``. Atoms are ``[A-Za-z0-9_.:-]+`` not starting with a
digit or sign; numbers are decimals. Errors carry the 0-based character position.
"""

from __future__ import annotations

import re
from decimal import Decimal
from typing import Any

from chain.encoding import to_milli
from chain.exceptions import EncodingError, TermSyntaxError

Arg = str | Decimal | list[Any]

_ATOM = re.compile(r"[A-Za-z_][A-Za-z0-9_.:-]*")
_NUMBER = re.compile(r"[-+]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][-+]?[0-9]+)?")  # ASCII digits
MAX_TERM_LENGTH = 4096


class _Parser:
    def __init__(self, text: str) -> None:
        self.text = text
        self.pos = 0

    def fail(self, message: str) -> TermSyntaxError:
        return TermSyntaxError(message, self.pos)

    def skip(self) -> None:
        while self.pos < len(self.text) and self.text[self.pos].isspace():
            self.pos += 1

    def expect(self, char: str) -> None:
        self.skip()
        if self.pos >= len(self.text) or self.text[self.pos] != char:
            found = repr(self.text[self.pos]) if self.pos < len(self.text) else "end of input"
            raise self.fail(f"expected {char!r}, found {found}")
        self.pos += 1

    def peek(self) -> str:
        self.skip()
        return self.text[self.pos] if self.pos < len(self.text) else ""

    def atom(self) -> str:
        self.skip()
        match = _ATOM.match(self.text, self.pos)
        if not match:
            raise self.fail("expected a name")
        self.pos = match.end()
        return match.group()

    def arg(self, depth: int) -> Arg:
        if depth > 8:
            raise self.fail("lists nested too deeply")
        char = self.peek()
        if char == "[":
            self.pos += 1
            items = self.args("]", depth + 1)
            return items
        match = _NUMBER.match(self.text, self.pos)
        if match and match.group():
            self.pos = match.end()
            return Decimal(match.group())
        return self.atom()

    def args(self, close: str, depth: int) -> list[Arg]:
        items: list[Arg] = []
        if self.peek() == close:
            self.pos += 1
            return items
        while True:
            items.append(self.arg(depth))
            if self.peek() == ",":
                self.pos += 1
                continue
            self.expect(close)
            return items

    def term(self) -> tuple[str, list[Arg], list[int]]:
        functor = self.atom()
        self.expect("(")
        starts: list[int] = []
        items: list[Arg] = []
        if self.peek() == ")":
            self.pos += 1
        else:
            while True:
                self.skip()
                starts.append(self.pos)
                items.append(self.arg(0))
                if self.peek() == ",":
                    self.pos += 1
                    continue
                self.expect(")")
                break
        self.skip()
        if self.pos != len(self.text):
            raise self.fail("unexpected text after the term")
        return functor, items, starts


def _atom(args: list[Arg], i: int, starts: list[int], what: str) -> str:
    value = args[i]
    if not isinstance(value, str):
        raise TermSyntaxError(f"{what} must be a name", starts[i])
    return value


def _number(args: list[Arg], i: int, starts: list[int], what: str) -> Decimal:
    value = args[i]
    if not isinstance(value, Decimal):
        raise TermSyntaxError(f"{what} must be a number", starts[i])
    return value


def _milli(value: Decimal, at: int, what: str) -> int:
    """``value`` in thousandths; one the chain cannot hold is an error at ``at``."""
    try:
        return to_milli(value)
    except EncodingError as exc:
        raise TermSyntaxError(f"{what}: {exc}", at) from exc


def _arity(functor: str, args: list[Arg], allowed: tuple[int, ...], text: str) -> None:
    if len(args) not in allowed:
        want = " or ".join(str(n) for n in allowed)
        raise TermSyntaxError(f"{functor} takes {want} arguments, got {len(args)}", len(text))


def parse_term(text: str) -> dict[str, Any]:
    """The JSON payload for one term of the paper's notation."""
    if len(text) > MAX_TERM_LENGTH:
        raise TermSyntaxError(f"term longer than {MAX_TERM_LENGTH} characters", MAX_TERM_LENGTH)
    functor, args, starts = _Parser(text).term()
    if functor == "role":
        _arity(functor, args, (2,), text)
        caps = args[1]
        if not isinstance(caps, list) or not all(isinstance(c, str) for c in caps):
            raise TermSyntaxError("role capabilities must be a list of names", starts[1])
        return {"kind": "role", "name": _atom(args, 0, starts, "role name"), "capabilities": caps}
    if functor == "region":
        _arity(functor, args, (2,), text)
        pos = args[1]
        if (
            not isinstance(pos, list)
            or len(pos) != 2
            or not all(isinstance(c, Decimal) for c in pos)
        ):
            raise TermSyntaxError("region position must be [x, y]", starts[1])
        return {
            "kind": "region",
            "name": _atom(args, 0, starts, "region name"),
            "position_milli": [_milli(c, starts[1], "region position") for c in pos],
        }
    if functor == "task":
        _arity(functor, args, (4, 5), text)
        reward = 0
        if len(args) == 5:
            reward = _milli(_number(args, 4, starts, "reward"), starts[4], "reward")
        return {
            "kind": "task",
            "task": {
                "id": _atom(args, 0, starts, "task id"),
                "name": _atom(args, 1, starts, "task name"),
                "type": "AT",
                "region": _atom(args, 2, starts, "region"),
                "role": _atom(args, 3, starts, "role"),
                "reward_milli": reward,
            },
        }
    if functor == "bid":
        _arity(functor, args, (3,), text)
        return {
            "kind": "bid",
            "task": _atom(args, 0, starts, "task id"),
            "value_milli": _milli(_number(args, 1, starts, "bid value"), starts[1], "bid value"),
            "robot": _atom(args, 2, starts, "robot"),
        }
    if functor == "withdraw":
        _arity(functor, args, (2,), text)
        return {
            "kind": "withdraw",
            "task": _atom(args, 0, starts, "task id"),
            "robot": _atom(args, 1, starts, "robot"),
        }
    raise TermSyntaxError(
        f"unknown term {functor!r}; expected role, region, task, bid or withdraw", 0
    )


def format_payload(payload: dict[str, Any]) -> str | None:
    """The paper's notation for a payload, where it has one (for logs and the demo)."""
    kind = payload.get("kind")
    if kind == "bid":
        value = Decimal(payload["value_milli"]) / 1000
        return f"bid({payload['task']}, {value.normalize():f}, {payload['robot']})"
    if kind == "withdraw":
        return f"withdraw({payload['task']}, {payload['robot']})"
    if kind == "role":
        return f"role({payload['name']}, [{', '.join(payload['capabilities'])}])"
    if kind == "task" and payload["task"].get("type") == "AT":
        t = payload["task"]
        return f"task({t['id']}, {t['name']}, {t['region']}, {t['role']})"
    if kind == "region":
        x, y = (Decimal(c) / 1000 for c in payload["position_milli"])
        return f"region({payload['name']}, [{x.normalize():f}, {y.normalize():f}])"
    return None
