"""The REST side of the ``flotilla`` CLI: chains, transactions, missions, watch.

Every command talks to one daemon (``--url``, env ``FLOTILLA_URL``, default
``http://127.0.0.1:8000``) with its bearer token (``--token``, env ``FLOTILLA_API_TOKEN``,
or ``--token-file``, e.g. ``<data_dir>/api_token``). A chain may be named by its id or, when
unambiguous, by its name. Exit codes: 0 done, 1 the daemon refused (its reason is
printed), 2 bad usage or input, 3 the daemon cannot be reached.
"""

from __future__ import annotations

import json
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from chain.exceptions import TermSyntaxError
from chain.terms import parse_term
from flotilla.cluster import numbered_terms
from flotilla.demo import iter_sse


class CliError(Exception):
    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class Client:
    def __init__(self, url: str, token: str | None, timeout: float = 10.0) -> None:
        self.url = url.rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def request(self, method: str, path: str, **kwargs: Any) -> Any:
        try:
            response = self.http.request(method, path, **kwargs)
        except httpx.ConnectError as exc:
            raise CliError(f"cannot reach the daemon at {self.url} (is it running?)", 3) from exc
        except httpx.HTTPError as exc:
            raise CliError(f"{method} {path}: {exc}", 3) from exc
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            if isinstance(detail, list):  # FastAPI's validation errors
                detail = "; ".join(
                    f"{'.'.join(map(str, d.get('loc', [])))}: {d.get('msg')}" for d in detail
                )
            hint = (
                " (give --token or set FLOTILLA_API_TOKEN)" if response.status_code == 401 else ""
            )
            raise CliError(f"{response.status_code}: {detail}{hint}", 1)
        return response.json()

    def resolve(self, chain: str) -> str:
        chains = self.request("GET", "/chains")
        ids = [c["chain_id"] for c in chains]
        if chain in ids:
            return chain
        named = [c["chain_id"] for c in chains if c.get("name") == chain and c.get("joined")]
        if len(named) == 1:
            return str(named[0])
        if len(named) > 1:
            raise CliError(f"several chains are named {chain}: {', '.join(named)}; give the id", 2)
        raise CliError(f"no chain {chain!r} on {self.url}", 1)


def table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def line(r: list[str]) -> str:
        return "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()

    return "\n".join([line(header), line(["-" * w for w in widths]), *(line(r) for r in rows)])


def cmd_chains_list(client: Client, out: Callable[[str], None]) -> None:
    chains = client.request("GET", "/chains")
    if not chains:
        out("no chains (create one: flotilla chains create NAME)")
        return
    rows = [
        [c["chain_id"], c.get("name", ""), c.get("creator", ""), str(c.get("height", "-")),
         "yes" if c["joined"] else "invited", "yes" if c.get("perceiving") else "no"]
        for c in chains
    ]  # fmt: skip
    out(table(rows, ["chain", "name", "creator", "height", "joined", "perceiving"]))


def load_mission(path: Path) -> dict[str, Any]:
    """A mission file: JSON, TOML, or the paper's terms one per line (any other suffix)."""
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
        elif path.suffix == ".toml":
            data = tomllib.loads(path.read_text())
        else:
            return {"terms": _checked_terms(path)}
    except FileNotFoundError as exc:
        raise CliError(f"{path} not found", 2) from exc
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CliError(f"{path}: {exc}", 2) from exc
    if not isinstance(data, dict):
        raise CliError(f"{path}: a mission is an object with regions, roles and tasks", 2)
    data.pop("robots", None)  # an instance file (simulate) may be posted as a mission too
    return data


def _checked_terms(path: Path) -> list[str]:
    """The terms of a ``.terms`` file, each parsed here first, so that one that does not
    parse is named by its line (the daemon only sees the list)."""
    numbered = numbered_terms(path)
    for number, term in numbered:
        try:
            parse_term(term)
        except TermSyntaxError as exc:
            raise CliError(f"{path}:{number}: {exc}", 2) from exc
    return [term for _, term in numbered]


def progress_line(allocation: dict[str, Any], detail: dict[str, Any]) -> str:
    leaves = [t for t, s in allocation["tasks"].items() if _is_leaf(t, detail["tasks"])]
    held = sum(1 for leaf in leaves if leaf in allocation["assignments"])
    return (
        f"{allocation['status']} at height {allocation['height']}: {held}/{len(leaves)} atomic "
        f"tasks held, value {allocation['value']}"
    )


def _is_leaf(task_id: str, tasks: list[dict[str, Any]]) -> bool:
    for t in tasks:
        if t["id"] == task_id:
            return bool(t["type"] == "AT")
        if _is_leaf(task_id, t.get("subtasks", [])):
            return True
    return False


def stage_of(life: dict[str, Any] | None) -> tuple[str, str]:
    """An atomic task's lifecycle stage (with its progress, since when) and how long it
    waited to be assigned, as ``watch`` shows them."""
    if life is None:
        return "-", "-"
    stage = life["stage"]
    if stage == "underway" and life.get("progress") is not None:
        stage += f" {life['progress']}%"
    since = time.strftime("%H:%M:%S", time.localtime(life["events"][-1]["at_ms"] / 1000))
    waited = "-" if life.get("waited_ms") is None else f"{life['waited_ms'] / 1000:.1f} s"
    return f"{stage} since {since}", waited


def render_watch(
    allocation: dict[str, Any],
    detail: dict[str, Any],
    lifecycle: dict[str, dict[str, Any]] | None = None,
) -> str:
    rows: list[list[str]] = []
    lives = lifecycle or {}

    def walk(task: dict[str, Any], depth: int) -> None:
        status = allocation["tasks"].get(task["id"], {"status": "bidding", "robots": []})
        where = f"{task.get('role')} @ {task.get('region')}" if task["type"] == "AT" else ""
        shown = status["status"] + (" (done)" if status.get("done") else "")
        holder = ", ".join(status["robots"]) or "-"
        stage, waited = stage_of(lives.get(task["id"])) if task["type"] == "AT" else ("", "")
        rows.append(["  " * depth + task["id"], task["type"], where, shown, stage, waited, holder])
        for sub in task.get("subtasks", []):
            walk(sub, depth + 1)

    for task in detail["tasks"]:
        walk(task, 0)
    head = f"{detail['name']} ({detail['chain_id']}) · {detail['strategy']}"
    head += f" · {progress_line(allocation, detail)}"
    columns = ["task", "type", "role @ region", "status", "stage", "waited", "holder"]
    return head + "\n" + table(rows, columns)


def cmd_watch(
    client: Client,
    chain: str,
    out: Callable[[str], None],
    *,
    once: bool,
    until_final: bool,
    timeout: float | None,
) -> int:
    chain_id = client.resolve(chain)
    deadline = None if timeout is None else time.monotonic() + timeout
    tty = sys.stdout.isatty() and not once

    def show() -> str:
        allocation = client.request("GET", f"/chains/{chain_id}/allocation")
        detail = client.request("GET", f"/chains/{chain_id}")
        try:
            lifecycle = client.request("GET", f"/chains/{chain_id}/lifecycle")
        except CliError:  # a daemon of the version before: no lifecycle to show
            lifecycle = None
        text = render_watch(allocation, detail, lifecycle)
        out(("\x1b[2J\x1b[H" if tty else "") + text + ("" if tty else "\n"))
        return str(allocation["status"])

    status = show()
    if once or (until_final and status == "final"):
        return 0
    try:
        with client.http.stream(
            "GET", f"/chains/{chain_id}/events", timeout=httpx.Timeout(10, read=30)
        ) as stream:
            for kind, _data in iter_sse(stream, pings=True):
                if deadline is not None and time.monotonic() > deadline:
                    raise CliError("timed out waiting for the allocation to be final", 1)
                if kind == "block":
                    status = show()
                    if until_final and status == "final":
                        return 0
    except httpx.HTTPError as exc:
        raise CliError(f"the event stream broke: {exc}", 3) from exc
    return 0
