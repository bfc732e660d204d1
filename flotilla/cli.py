"""``flotilla``: the command-line client.

    flotilla demo                          the paper's case study on four daemons
    flotilla chains [create|show|share|remove|rekey|attest|delete|join]
    flotilla enrol [code|pin|join]
    flotilla tx CHAIN TERM...              insertTransaction (the paper's terms or --payload)
    flotilla mission post CHAIN FILE       a mission as JSON, TOML or terms
    flotilla watch CHAIN                   a live table of tasks and holders
    flotilla simulate FILE / optimum FILE  in memory, no daemons
    flotilla bench [--quality]             the benchmarks (from a source checkout)
    flotilla keys show|generate DATA_DIR   a daemon's Ed25519 key
    flotilla certs --out DIR NAME...       a CA and certificates for Zenoh TLS

Exit codes: 0 done, 1 the daemon refused or the work failed, 2 bad usage or input,
3 the daemon cannot be reached.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

if TYPE_CHECKING:
    from flotilla.client import Client

DEFAULT_URL = "http://127.0.0.1:8000"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` shows each option's default, unless it has none worth saying."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        default = action.default
        if default is None or default is False or default in ([], argparse.SUPPRESS):
            return action.help
        if not action.help:
            return action.help
        return super()._get_help_string(action)


def connection_options() -> argparse.ArgumentParser:
    """--url, --token and --token-file, given before the command or after it (either is
    kept: ``flotilla --url X chains`` and ``flotilla chains --url X``)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--url",
        default=argparse.SUPPRESS,
        help=f"daemon API (env FLOTILLA_URL; default {DEFAULT_URL})",
    )
    p.add_argument(
        "--token", default=argparse.SUPPRESS, help="bearer token (env FLOTILLA_API_TOKEN)"
    )
    p.add_argument(
        "--token-file",
        type=Path,
        default=argparse.SUPPRESS,
        help="read the token from a file (<data_dir>/api_token)",
    )
    return p


def connection_defaults(args: argparse.Namespace) -> argparse.Namespace:
    """The connection options not given, from the environment, else their defaults."""
    defaults = {
        "url": os.environ.get("FLOTILLA_URL", DEFAULT_URL),
        "token": os.environ.get("FLOTILLA_API_TOKEN"),
        "token_file": None,
    }
    for key, value in defaults.items():
        if not hasattr(args, key):
            setattr(args, key, value)
    return args


def build_parser() -> argparse.ArgumentParser:
    connection = connection_options()
    parser = argparse.ArgumentParser(
        prog="flotilla",
        description="Flotilla: decentralised task allocation for robots over a blockchain.",
        epilog="Daemon commands use --url (env FLOTILLA_URL) and --token (env FLOTILLA_API_TOKEN),"
        " before the command or after it.",
        parents=[connection],
        formatter_class=HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        return sub.add_parser(name, formatter_class=HelpFormatter, **kwargs)

    def daemon_command(
        name: str, help: str, description: str | None = None
    ) -> argparse.ArgumentParser:
        return command(name, help=help, description=description, parents=[connection])

    demo = command("demo", help="run the paper's flooding case study on four daemons")
    demo.add_argument("--keep", action="store_true", help="keep the daemons' data directories")
    demo.add_argument(
        "--strategy",
        choices=["market", "propose", "bundles"],
        default="market",
        help="market: the paper's auction; propose: Flotilla's default; "
        "bundles: bundle bids, utilities kept private",
    )

    chains = daemon_command(
        "chains",
        help="list, create, show, share, remove, rekey, attest, pause, resume, join or delete "
        "chains",
    )
    chains.add_argument("action", nargs="?", default="list",
                        choices=["list", "create", "show", "share", "remove", "rekey", "attest",
                                 "pause", "resume", "join", "delete"])  # fmt: skip
    chains.add_argument(
        "args",
        nargs="*",
        help="create NAME | show CHAIN | share CHAIN ROBOT... | remove CHAIN ROBOT | "
        "rekey CHAIN ROBOT | attest CHAIN ROBOT CAP,CAP... | pause CHAIN ROBOT | "
        "resume CHAIN ROBOT | join CHAIN | delete CHAIN",
    )
    chains.add_argument(
        "--key", help="rekey: the robot's new public key (default: ask the robot over Zenoh)"
    )
    chains.add_argument("--strategy", choices=["propose", "market", "bundles"], default="propose")
    chains.add_argument(
        "--validators",
        help="create: comma-separated members that validate (default: the organisation), "
        "e.g. org,UAV1,UAV2,USV1",
    )
    chains.add_argument(
        "--wait",
        type=float,
        default=15.0,
        help="share, create --validators: seconds to wait for robots to be reachable",
    )

    enrol = daemon_command(
        "enrol",
        help="enrol a robot: a one-time code on orgd (code), the code on the robot (join)",
        description="On orgd: `enrol code ROBOT` prints a one-time code, `enrol pin ROBOT KEY` "
        "pins a key you already know. On the robot (--url of robotd): `enrol join ORG CODE`.",
    )
    enrol.add_argument("action", choices=["code", "pin", "join"])
    enrol.add_argument("args", nargs="+", help="code ROBOT | pin ROBOT KEY | join ORG CODE")
    enrol.add_argument("--ttl", type=float, default=600, help="code: seconds it stays valid")

    tx = daemon_command("tx", help="insertTransaction: one or more terms, or --payload JSON")
    tx.add_argument("chain")
    tx.add_argument("terms", nargs="*", help='e.g. "bid(t1, 5, USV1)"')
    tx.add_argument("--payload", action="append", default=[], help="a JSON payload (repeatable)")

    mission = daemon_command(
        "mission",
        help="post a mission (JSON, TOML or a file of terms), or cancel one of its tasks",
        description="`mission post CHAIN FILE` posts regions, roles and tasks; `mission "
        "cancel CHAIN TASK` cancels a task (a root task, none of it done): its holders let go "
        "of it everywhere.",
    )
    mission.add_argument("action", choices=["post", "cancel"])
    mission.add_argument("chain")
    mission.add_argument("target", metavar="FILE|TASK", help="post: the file; cancel: the task id")

    watch = daemon_command("watch", help="a live table of the chain's tasks and holders")
    watch.add_argument("chain")
    watch.add_argument("--once", action="store_true", help="print the table once and exit")
    watch.add_argument(
        "--until-final", action="store_true", help="exit 0 once the allocation is final"
    )
    watch.add_argument("--timeout", type=float, help="give up after this many seconds (exit 1)")

    sim = command(
        "simulate",
        help="run the allocation mechanism on an instance file, in memory (no network)",
        description="Prints {assignments, value, rounds, transactions, status} as JSON.",
    )
    sim.add_argument("file", type=Path, help="JSON with regions, roles, tasks and robots")
    sim.add_argument("--strategy", choices=["propose", "market", "bundles"], default="propose")
    opt = command(
        "optimum",
        help="solve the instance's MILP (SPEC §4) with HiGHS",
        description="Prints the optimal allocation in the same JSON shape as simulate.",
    )
    opt.add_argument("file", type=Path)
    opt.add_argument("--greedy", action="store_true", help="the sequential greedy instead")
    opt.add_argument("--time-limit", type=float, default=60.0, help="seconds for HiGHS")

    bench = command("bench", help="run the benchmarks (needs a source checkout)")
    bench.add_argument("--quality", action="store_true", help="allocation quality vs the optimum")
    bench.add_argument("--quick", action="store_true", help="fewer sizes and runs")

    keys = command("keys", help="show or create a daemon's Ed25519 key")
    keys.add_argument("action", choices=["show", "generate"])
    keys.add_argument("data_dir", type=Path)
    keys.add_argument("--name", default="daemon", help="only labels the output")

    certs = command("certs", help="make a CA and per-daemon certificates for Zenoh TLS")
    certs.add_argument("names", nargs="+", help="daemon names, e.g. org USV1 UAV1 UAV2")
    certs.add_argument("--out", type=Path, required=True, help="directory for the PEM files")
    certs.add_argument(
        "--host", action="append", default=[], help="extra DNS name or IP (repeatable)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = connection_defaults(parser.parse_args(argv))
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130


def run(args: argparse.Namespace) -> int:
    from flotilla.client import CliError

    try:
        if args.command == "demo":
            from flotilla.demo import main as demo_main

            return demo_main(keep=args.keep, strategy=args.strategy)
        if args.command in ("simulate", "optimum"):
            return run_offline(args)
        if args.command == "bench":
            return run_bench(args)
        if args.command == "keys":
            return run_keys(args)
        if args.command == "certs":
            from flotilla.certs import make_certs

            for path in make_certs(args.out, args.names, args.host):
                print(path)
            return 0
        return run_daemon_command(args)
    except CliError as exc:
        print(f"flotilla {args.command}: {exc}", file=sys.stderr)
        return exc.code


def run_offline(args: argparse.Namespace) -> int:
    from flotilla.instances import InstanceError, run_optimum, run_simulation

    try:
        if args.command == "simulate":
            result = run_simulation(args.file, args.strategy)
        else:
            result = run_optimum(args.file, greedy=args.greedy, time_limit=args.time_limit)
    except InstanceError as exc:
        print(f"flotilla {args.command}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from flotilla.client import CliError

    root = Path(__file__).resolve().parent.parent
    if not (root / "bench" / "run.py").exists():
        raise CliError("the benchmarks live in bench/ of a source checkout", 2)
    module = "bench.quality" if args.quality else "bench.run"
    extra = (
        (["--instances", "5", "--robots", "5", "20", "35"] if args.quality else ["--quick"])
        if args.quick
        else []
    )
    return subprocess.call([sys.executable, "-m", module, *extra], cwd=root)


def run_keys(args: argparse.Namespace) -> int:
    from chain.exceptions import ChainError
    from chain.keys import KEY_FILE, load_or_create_signer
    from flotilla.client import CliError

    path = args.data_dir / KEY_FILE
    if args.action == "show" and not path.exists():
        raise CliError(f"no key in {args.data_dir} (flotilla keys generate {args.data_dir})", 1)
    try:
        signer = load_or_create_signer(args.name, args.data_dir)
    except (ChainError, OSError) as exc:
        raise CliError(str(exc), 1) from exc
    print(signer.public_key)
    return 0


def run_daemon_command(args: argparse.Namespace) -> int:
    from flotilla.client import Client, CliError, cmd_chains_list, cmd_watch, load_mission

    token = args.token
    if args.token_file is not None:
        try:
            token = args.token_file.read_text().strip()
        except OSError as exc:
            raise CliError(f"cannot read the token: {exc}", 2) from exc
    client = Client(args.url, token)
    out = print
    try:
        if args.command == "chains":
            return run_chains(client, args)
        if args.command == "enrol":
            return run_enrol(client, args)
        if args.command == "tx":
            items = [{"term": t} for t in args.terms]
            for text in args.payload:
                try:
                    items.append({"payload": json.loads(text)})
                except json.JSONDecodeError as exc:
                    raise CliError(f"--payload is not JSON: {exc}", 2) from exc
            if not items:
                raise CliError("give at least one term or --payload", 2)
            chain_id = client.resolve(args.chain)
            result = client.request("POST", f"/chains/{chain_id}/transactions", json=items)
            for tx_id in result["tx_ids"]:
                out(tx_id)
            return 0
        if args.command == "mission" and args.action == "cancel":
            chain_id = client.resolve(args.chain)
            path = f"/chains/{chain_id}/tasks/{quote(args.target, safe='')}"
            result = client.request("DELETE", path)
            out(f"cancelling {args.target} on {chain_id}: {result['tx_ids'][0]}")
            return 0
        if args.command == "mission":
            body = load_mission(Path(args.target))
            chain_id = client.resolve(args.chain)
            result = client.request("POST", f"/chains/{chain_id}/mission", json=body)
            out(f"posted {len(result['tx_ids'])} transactions to {chain_id}")
            for warning in result.get("warnings", []):
                print(f"warning: {warning}", file=sys.stderr)
            return 0
        if args.command == "watch":
            return cmd_watch(
                client,
                args.chain,
                out,
                once=args.once,
                until_final=args.until_final,
                timeout=args.timeout,
            )
        cmd_chains_list(client, out)
        return 0
    finally:
        client.close()


def retry_unreachable(wait: float, call: Callable[[], Any]) -> Any:
    """``call()``, again while a robot it names is still starting (not reachable yet)."""
    from flotilla.client import CliError

    deadline = time.monotonic() + wait
    while True:
        try:
            return call()
        except CliError as exc:
            if "not reachable" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def run_enrol(client: Client, args: argparse.Namespace) -> int:
    from flotilla.client import CliError

    want = {"code": 1, "pin": 2, "join": 2}[args.action]
    if len(args.args) != want:
        usage = {"code": "ROBOT", "pin": "ROBOT KEY", "join": "ORG CODE"}[args.action]
        raise CliError(f"enrol {args.action} {usage}", 2)
    if args.action == "code":
        body = {"robot": args.args[0], "ttl_s": args.ttl}
        result = client.request("POST", "/enrolments", json=body)
        print(result["code"])
        print(
            f"give it to {result['robot']} within {args.ttl:g} s: flotilla enrol join "
            f"{result['organisation']} {result['code']} --url <robot>  (this organisation's "
            f"key: {result['key']})",
            file=sys.stderr,
        )
    elif args.action == "pin":
        result = client.request(
            "POST", "/enrolments", json={"robot": args.args[0], "key": args.args[1]}
        )
        print(f"{result['robot']} is pinned to {result['key']}")
    else:
        result = client.request(
            "POST", "/enrol", json={"organisation": args.args[0], "code": args.args[1]}
        )
        print(f"enrolled with {result['organisation']} ({result['key']})")
    return 0


def run_chains(client: Client, args: argparse.Namespace) -> int:
    from flotilla.client import CliError, cmd_chains_list

    need = {"create": 1, "show": 1, "join": 1, "delete": 1}
    if args.action in need and len(args.args) != need[args.action]:
        raise CliError(f"chains {args.action} takes one argument", 2)
    if args.action == "share" and len(args.args) < 2:
        raise CliError("chains share CHAIN ROBOT [ROBOT...]", 2)
    if args.action in ("remove", "rekey", "pause", "resume") and len(args.args) != 2:
        raise CliError(f"chains {args.action} CHAIN ROBOT", 2)
    if args.action == "attest" and len(args.args) != 3:
        raise CliError("chains attest CHAIN ROBOT CAPABILITY[,CAPABILITY...]", 2)
    if args.action == "list":
        cmd_chains_list(client, print)
    elif args.action == "create":
        body: dict[str, Any] = {"name": args.args[0], "strategy": args.strategy}
        if args.validators:
            body["validators"] = [v.strip() for v in args.validators.split(",") if v.strip()]
        result = retry_unreachable(args.wait, lambda: client.request("POST", "/chains", json=body))
        print(result["chain_id"])
    elif args.action == "show":
        print(
            json.dumps(client.request("GET", f"/chains/{client.resolve(args.args[0])}"), indent=2)
        )
    elif args.action == "share":
        chain_id = client.resolve(args.args[0])
        members = {"members": args.args[1:]}
        result = retry_unreachable(
            args.wait, lambda: client.request("POST", f"/chains/{chain_id}/share", json=members)
        )
        print(f"shared {chain_id} with {', '.join(result['members'])}")
    elif args.action == "remove":
        chain_id, robot = client.resolve(args.args[0]), args.args[1]
        client.request("DELETE", f"/chains/{chain_id}/members/{quote(robot, safe='')}")
        print(f"removing {robot} from {chain_id}")
    elif args.action in ("pause", "resume"):
        chain_id, robot = client.resolve(args.args[0]), args.args[1]
        client.request(
            "PUT",
            f"/chains/{chain_id}/members/{quote(robot, safe='')}/paused",
            json={"paused": args.action == "pause"},
        )
        print(f"{'pausing' if args.action == 'pause' else 'resuming'} {robot} on {chain_id}")
    elif args.action == "rekey":
        chain_id, robot = client.resolve(args.args[0]), args.args[1]
        body = {} if args.key is None else {"key": args.key}
        result = retry_unreachable(
            args.wait,
            lambda: client.request(
                "PUT", f"/chains/{chain_id}/members/{quote(robot, safe='')}", json=body
            ),
        )
        print(f"re-keying {robot} on {chain_id} to {result['key']}")
    elif args.action == "attest":
        chain_id, robot = client.resolve(args.args[0]), args.args[1]
        caps = [c.strip() for c in args.args[2].split(",") if c.strip()]
        client.request(
            "PUT",
            f"/chains/{chain_id}/members/{quote(robot, safe='')}/capabilities",
            json={"capabilities": caps},
        )
        print(f"attesting {robot} on {chain_id}: {', '.join(caps) or 'nothing'}")
    elif args.action == "join":
        print(client.request("POST", f"/chains/{args.args[0]}/join")["chain_id"])
    elif args.action == "delete":
        chain_id = client.resolve(args.args[0])
        client.request("DELETE", f"/chains/{chain_id}")
        print(f"deleted {chain_id} here")
    return 0


if __name__ == "__main__":
    sys.exit(main())
