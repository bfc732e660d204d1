"""Configuration: file, environment and flags, with clear errors."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest

from chain.keys import load_or_create_signer
from flotilla.cluster import EXAMPLES
from flotilla.config import ConfigError, OrgConfig, RobotConfig, load_config, resolve_token
from robotd.cli import main as robotd_main


def test_the_example_robot_config_loads() -> None:
    config = load_config(RobotConfig, EXAMPLES / "USV1.toml", env={})
    assert config.name == "USV1"
    assert config.capabilities == ["sail", "waterCollector"]
    assert config.utilities == {"t1": 5.0}
    assert config.data_dir == EXAMPLES / "var" / "USV1"  # relative to the file
    assert config.zenoh.connect == ["tcp/127.0.0.1:7447"]


def test_env_then_flags_override_the_file() -> None:
    env = {
        "FLOTILLA_MAX_TASKS": "3",
        "FLOTILLA_ZENOH_CONNECT": "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447",
    }
    config = load_config(
        RobotConfig, EXAMPLES / "UAV1.toml", env=env, overrides={"api": "127.0.0.1:9999"}
    )
    assert config.max_tasks == 3
    assert config.zenoh.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert config.port == 9999
    flagged = load_config(RobotConfig, EXAMPLES / "UAV1.toml", env=env, overrides={"max_tasks": 1})
    assert flagged.max_tasks == 1
    assert flagged.zenoh.lease == 1.0  # Zenoh's link lease, in seconds
    slow = load_config(RobotConfig, EXAMPLES / "UAV1.toml", env={"FLOTILLA_ZENOH_LEASE": "5"})
    assert slow.zenoh.lease == 5.0
    assert flagged.zenoh.mode == "peer"
    as_client = {"FLOTILLA_ZENOH_MODE": "client", "FLOTILLA_ZENOH_LISTEN": ""}  # listens on none
    client = load_config(RobotConfig, EXAMPLES / "UAV1.toml", env=as_client)
    assert client.zenoh.mode == "client"
    router = load_config(RobotConfig, EXAMPLES / "UAV1.toml", env={},
                         overrides={"zenoh": {"mode": "router"}})  # fmt: skip
    assert router.zenoh.mode == "router"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('name = "bad name"\ndata_dir = "d"', "name"),
        ('name = "r"\ndata_dir = "d"\nmax_tasks = -1', "max_tasks"),
        ('name = "r"\ndata_dir = "d"\napi = "nohost"', "host:port"),
        ('name = "r"\ndata_dir = "d"\nunknown_key = 1', "unknown_key"),
        ('name = "r"\ndata_dir = "d"\n[zenoh]\nlisten = ["127.0.0.1:7447"]', "Zenoh endpoint"),
        ('name = "r"\ndata_dir = "d"\n[zenoh]\nlease = 0.1', "lease"),
        ('name = "r"\ndata_dir = "d"\n[zenoh]\nmode = "hub"', "mode"),
        ('name = "r"\ndata_dir = "d"\n[zenoh]\nmode = "client"', "routers"),
        (
            'name = "r"\ndata_dir = "d"\n[zenoh]\nmode = "client"\nconnect = ["tcp/h:1"]\n'
            'listen = ["tcp/h:2"]',
            "listens on nothing",
        ),
        ('name = "r"\ndata_dir = "d"\n[zenoh]\nmode = "router"', "needs zenoh.listen"),
        (
            'name = "org"\ndata_dir = "d"\n[zenoh]\nmode = "router"\nlisten = ["tls/h:1"]\n'
            'require_tls = true\npeers = ["org", "r"]\nrouters = ["r"]\n'
            '[zenoh.tls]\nroot_ca_certificate = "ca.pem"\nenable_mtls = true',
            "must name this router, org",
        ),
        ('name = "r"\ndata_dir = "d"\n[zenoh]\nrouters = ["org"]', "access control"),
        (
            'name = "r"\ndata_dir = "d"\n[zenoh]\nmode = "client"\nconnect = ["tcp/h:7447"]\n'
            'peers = ["r", "org"]',
            "needs zenoh.routers",
        ),
        (
            'name = "r"\ndata_dir = "d"\n[zenoh]\npeers = ["r"]\nrouters = ["org"]',
            "'org' is not one of zenoh.peers",
        ),
        ('name = "r"\ndata_dir = "d"\norganisations = ["xyz"]', "public key"),
        ('name = "r"\ndata_dir = "d"\nposition = [1, "a"]', "position"),
        ('name = "r"\nthis is not toml', "config file"),
        ('data_dir = "d"', "name"),
    ],
)
def test_bad_config_files_name_the_key(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "robot.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_config(RobotConfig, path, env={})


def test_missing_config_file() -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(OrgConfig, Path("/nonexistent/org.toml"), env={})


def test_cli_exits_2_with_a_message_on_bad_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "r.toml"
    path.write_text('name = "r"\ndata_dir = "d"\nmax_tasks = "many"')
    assert robotd_main(["--config", str(path)]) == 2
    assert "max_tasks" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text('name = "r"\ndata_dir = "d"')
    assert robotd_main(["--config", str(good), "--position", "1,x"]) == 2
    assert "--position must be x,y (two numbers), not '1,x'" in capsys.readouterr().err
    assert robotd_main(["--config", str(good), "--position", "1,2,3"]) == 2
    assert "position: Tuple should have at most 2 items" in capsys.readouterr().err


def test_a_bad_position_in_the_environment_is_named(tmp_path: Path) -> None:
    path = tmp_path / "r.toml"
    path.write_text('name = "r"\ndata_dir = "d"')
    with pytest.raises(ConfigError, match="FLOTILLA_POSITION must be x,y"):
        load_config(RobotConfig, path, env={"FLOTILLA_POSITION": "1,x"})
    config = load_config(RobotConfig, path, env={"FLOTILLA_POSITION": "1.5,-2"})
    assert config.position == (1.5, -2.0)


def test_token_from_config_env_or_generated_file(tmp_path: Path) -> None:
    config = OrgConfig(name="org", data_dir=tmp_path)
    assert resolve_token(config.model_copy(update={"api_token": "abc"}), env={}) == "abc"
    assert resolve_token(config, env={"FLOTILLA_API_TOKEN": "fromenv"}) == "fromenv"
    generated = resolve_token(config, env={})
    assert len(generated) >= 32
    assert resolve_token(config, env={}) == generated  # generated once
    mode = (tmp_path / "api_token").stat().st_mode
    assert stat.S_IMODE(mode) == 0o600


def test_keys_are_created_0600_and_reloaded(tmp_path: Path) -> None:
    signer = load_or_create_signer("org", tmp_path)
    assert stat.S_IMODE((tmp_path / "node.key").stat().st_mode) == 0o600
    assert load_or_create_signer("org", tmp_path).public_key == signer.public_key
    (tmp_path / "node.key").chmod(0o644)
    with pytest.raises(Exception, match="readable by others"):
        load_or_create_signer("org", tmp_path)


def test_json_logs_name_the_peer(tmp_path: Path) -> None:
    import json
    import secrets

    import httpx

    from flotilla.cluster import Cluster

    cluster = Cluster(tmp_path, secrets.token_urlsafe(8))
    org = cluster.add("org", "orgd", EXAMPLES / "org.toml")
    org.extra_args = ["--log-format", "json"]
    with cluster.running():
        assert httpx.get(f"{org.url}/health").json()["name"] == "org"
    lines = [json.loads(line) for line in org.logs().splitlines() if line.startswith("{")]
    assert lines, org.logs()
    assert all(entry["peer"] == "org" for entry in lines)
    assert any("organisation org up" in entry["msg"] for entry in lines)


def test_require_tls_from_the_environment_refuses_a_plain_endpoint(tmp_path: Path) -> None:
    env = {"FLOTILLA_ZENOH_REQUIRE_TLS": "true", "FLOTILLA_ZENOH_LISTEN": "tcp/127.0.0.1:1"}
    with pytest.raises(ConfigError) as refused:
        load_config(OrgConfig, None, env=env, overrides={"name": "o", "data_dir": str(tmp_path)})
    assert (
        "zenoh: Value error, require_tls: endpoint 'tcp/127.0.0.1:1' is not tls/host:port"
        in str(refused.value)
    )
