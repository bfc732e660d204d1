"""Daemon configuration (SPEC §2): a TOML file, then environment, then flags.

Every key can be set three ways; later ones win:
    file   ``--config PATH`` (TOML)
    env    ``FLOTILLA_<KEY>`` (``FLOTILLA_MAX_TASKS=2``; lists comma-separated;
           ``FLOTILLA_ZENOH_LISTEN``, ``FLOTILLA_ZENOH_CONNECT``, ``FLOTILLA_ZENOH_REQUIRE_TLS``,
           ``FLOTILLA_ZENOH_PEERS``, ``FLOTILLA_ZENOH_LEASE``, ``FLOTILLA_ZENOH_MODE``,
           ``FLOTILLA_ZENOH_ROUTERS``)
    flag   ``--max-tasks 2`` (see ``orgd --help``, ``robotd --help``)
A bad value is a ``ConfigError`` naming the key and the reason; nothing starts.
"""

from __future__ import annotations

import math
import os
import re
import secrets
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from chain.crypto import is_public_key
from chain.keys import read_secret, write_secret
from chain.model import is_name

NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
TOKEN_FILE = "api_token"


ZenohMode = Literal["peer", "client", "router"]
ZENOH_MODES = get_args(ZenohMode)


class ConfigError(Exception):
    pass


class TlsConfig(BaseModel):
    """Zenoh TLS (endpoints ``tls/host:port``); make the files with ``flotilla certs``."""

    model_config = ConfigDict(extra="forbid")
    root_ca_certificate: Path
    listen_certificate: Path | None = None
    listen_private_key: Path | None = None
    connect_certificate: Path | None = None
    connect_private_key: Path | None = None
    enable_mtls: bool = False

    def zenoh_settings(self) -> dict[str, object]:
        return {
            k: str(v) if isinstance(v, Path) else v
            for k, v in self.model_dump().items()
            if v is not None
        }


class ZenohConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    # peer: on the mesh, linked to every other peer (gossip completes it); router: a peer
    # that also relays for clients; client: linked to one router of ``connect`` at a time,
    # moving to the next when it is lost (chain.zenoh_transport, README "Topology").
    mode: ZenohMode = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast: bool = False
    tls: TlsConfig | None = None
    require_tls: bool = False  # refuse every link that is not TLS (Zenoh enforces it too)
    # The daemons (certificate common names) let onto the mesh, each publishing only on its
    # own keys (Zenoh access control, chain.zenoh_transport.access_control); needs mutual TLS.
    peers: list[str] = Field(default_factory=list)
    # With ``peers``: the routers among them, whose links carry everyone's messages (each
    # router holds its own clients to the rules above); needed by a client.
    routers: list[str] = Field(default_factory=list)
    # Seconds a link may stay silent before Zenoh closes it (a frozen or cut-off peer is
    # seen gone after about 3/4 of it). Keep-alives cost every pair of daemons on the mesh:
    # at 36 daemons on two cores a one-second lease costs some 0.8 of a core, five seconds
    # 0.2 (bench.scale); raise it for large fleets.
    lease: float = Field(default=1.0, ge=0.5, le=600)

    @model_validator(mode="after")
    def _tls_only(self) -> ZenohConfig:
        if self.require_tls:
            plain = [e for e in self.listen + self.connect if not e.startswith("tls/")]
            if plain:
                raise ValueError(f"require_tls: endpoint {plain[0]!r} is not tls/host:port")
            if self.tls is None:
                raise ValueError("require_tls needs [zenoh.tls] (make it with flotilla certs)")
        if self.mode == "client" and not self.connect:
            raise ValueError("mode client needs zenoh.connect: the endpoints of its routers")
        if self.mode == "client" and self.listen:
            raise ValueError("a client listens on nothing: drop zenoh.listen (its routers do)")
        if self.mode == "router" and not self.listen:
            raise ValueError("mode router needs zenoh.listen: its clients connect to it")
        if self.routers and not self.peers:
            raise ValueError("routers names relays for the access control of zenoh.peers")
        if self.peers:
            bad = [n for n in self.peers if not is_name(n)]
            if bad:
                raise ValueError(f"peers: {bad[0]!r} is not a daemon name")
            stray = [n for n in self.routers if n not in self.peers]
            if stray:
                raise ValueError(f"routers: {stray[0]!r} is not one of zenoh.peers")
            if self.mode == "client" and not self.routers:
                raise ValueError(
                    "a client under zenoh.peers needs zenoh.routers: everything reaches it "
                    "through a router, whose links access control must let through"
                )
            if not self.require_tls or self.tls is None or not self.tls.enable_mtls:
                raise ValueError(
                    "peers needs require_tls and [zenoh.tls] enable_mtls = true: a peer is "
                    "known by the common name of its certificate"
                )
        return self

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            if not re.match(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+", endpoint):
                raise ValueError(f"{endpoint!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447")
        return value


class DaemonConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=NAME_PATTERN)
    data_dir: Path
    api: str = "127.0.0.1:8000"
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    api_token: str | None = None
    api_token_file: Path | None = None
    api_body_limit: int = Field(default=1 << 20, ge=1024, le=1 << 30)
    api_rate: float = Field(default=100.0, ge=0, le=1e6)
    api_burst: int = Field(default=200, ge=1, le=1_000_000)
    log_level: str = "info"
    log_format: str = Field(default="text", pattern="^(text|json)$")
    lost_after: float = Field(default=1.5, gt=0, le=3600)

    @model_validator(mode="after")
    def _router_named(self) -> DaemonConfig:
        z = self.zenoh
        if z.peers and z.mode == "router" and self.name not in z.routers:
            raise ValueError(
                f"zenoh.routers must name this router, {self.name}: the others let through "
                "what it relays only from the routers listed there"
            )
        return self

    @field_validator("api")
    @classmethod
    def _api(cls, value: str) -> str:
        host, sep, port = value.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"{value!r} is not host:port")
        return value

    @field_validator("log_level")
    @classmethod
    def _level(cls, value: str) -> str:
        if value.lower() not in ("debug", "info", "warning", "error"):
            raise ValueError("log_level is debug, info, warning or error")
        return value.lower()

    @property
    def host(self) -> str:
        return self.api.rpartition(":")[0]

    @property
    def port(self) -> int:
        return int(self.api.rpartition(":")[2])


class OrgConfig(DaemonConfig):
    pass


class HookConfig(BaseModel):
    """What to run when the robot's allocated tasks change (its new desires)."""

    model_config = ConfigDict(extra="forbid")
    command: str | None = None  # run with the change as JSON on stdin
    url: str | None = None  # POSTed the change as JSON
    timeout: float = Field(default=10.0, gt=0, le=300)

    @field_validator("url")
    @classmethod
    def _url(cls, value: str | None) -> str | None:
        if value is not None and not re.match(r"^https?://", value):
            raise ValueError("hook url must start with http:// or https://")
        return value


class RobotConfig(DaemonConfig):
    api: str = "127.0.0.1:8100"
    capabilities: list[str] = Field(default_factory=list)
    max_tasks: int = Field(default=1, ge=0, le=10_000)
    position: tuple[float, float] = (0.0, 0.0)
    cost_per_unit: float = Field(default=1.0, ge=0)
    utilities: dict[str, float] = Field(default_factory=dict)
    organisations: list[str] = Field(default_factory=list)
    auto_join: bool = True
    publish_status: bool = True
    hook: HookConfig = Field(default_factory=HookConfig)

    @field_validator("position")
    @classmethod
    def _finite(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError("position must be finite")
        return value

    @field_validator("utilities")
    @classmethod
    def _utilities(cls, value: dict[str, float]) -> dict[str, float]:
        for key, v in value.items():
            if not math.isfinite(v):
                raise ValueError(f"utility of {key} must be finite")
        return value

    @field_validator("organisations")
    @classmethod
    def _keys(cls, value: list[str]) -> list[str]:
        for key in value:
            if not is_public_key(key):
                raise ValueError(f"{key!r} is not a public key (64 hex digits)")
        return value


C = TypeVar("C", bound=DaemonConfig)

_LIST_KEYS = {"capabilities", "organisations"}


def _from_env(env: Mapping[str, str], cls: type[DaemonConfig]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in cls.model_fields:
        if key == "zenoh":
            continue
        value = env.get(f"FLOTILLA_{key.upper()}")
        if value is None:
            continue
        if key in _LIST_KEYS:
            out[key] = [v.strip() for v in value.split(",") if v.strip()]
        elif key == "position":
            out[key] = parse_position(value, f"FLOTILLA_{key.upper()}")
        else:
            out[key] = value
    zenoh: dict[str, Any] = {}
    for key in ("listen", "connect", "peers", "routers"):
        value = env.get(f"FLOTILLA_ZENOH_{key.upper()}")
        if value is not None:
            zenoh[key] = [v.strip() for v in value.split(",") if v.strip()]
    for key in ("require_tls", "lease", "mode"):
        if env.get(f"FLOTILLA_ZENOH_{key.upper()}") is not None:
            zenoh[key] = env[f"FLOTILLA_ZENOH_{key.upper()}"]
    if zenoh:
        out["zenoh"] = zenoh
    return out


def parse_position(text: str, where: str) -> list[float]:
    """``x,y`` as two numbers, or a ``ConfigError`` naming ``where`` it came from."""
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"{where} must be x,y (two numbers), not {text!r}") from None


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def load_config(
    cls: type[C],
    path: Path | None,
    *,
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> C:
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"config file {path} not found") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path}: {exc}") from exc
    env = os.environ if env is None else env
    try:
        data = _merge(data, _from_env(env, cls))
    except ValueError as exc:
        raise ConfigError(f"environment: {exc}") from exc
    data = _merge(data, {k: v for k, v in (overrides or {}).items() if v is not None})
    for key in ("data_dir", "api_token_file"):
        if path is not None and key in data and not Path(data[key]).is_absolute():
            data[key] = str(Path(path).parent / data[key])
    tls = data.get("zenoh", {}).get("tls") if isinstance(data.get("zenoh"), dict) else None
    if path is not None and isinstance(tls, dict):
        for key, value in tls.items():
            if isinstance(value, str) and key != "enable_mtls" and not Path(value).is_absolute():
                tls[key] = str(Path(path).parent / value)
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or 'config'}: {err['msg']}"
            for err in exc.errors()
        )
        where = f" in {path}" if path else ""
        raise ConfigError(f"invalid configuration{where}: {problems}") from exc


def resolve_token(config: DaemonConfig, env: Mapping[str, str] | None = None) -> str:
    """The API token: from the config, else ``FLOTILLA_API_TOKEN``, else the first line of
    ``api_token_file``, else generated once into ``<data_dir>/api_token`` (mode 0600)."""
    if config.api_token:
        return config.api_token
    env = os.environ if env is None else env
    if env.get("FLOTILLA_API_TOKEN"):
        return env["FLOTILLA_API_TOKEN"]
    if config.api_token_file is not None:
        try:
            token = config.api_token_file.read_text().strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"api_token_file {config.api_token_file}: {exc}") from exc
        if not token:
            raise ConfigError(f"api_token_file {config.api_token_file} is empty")
        return token
    path = config.data_dir / TOKEN_FILE
    if not path.exists():
        write_secret(path, secrets.token_urlsafe(32).encode())
    return read_secret(path).decode().strip()
