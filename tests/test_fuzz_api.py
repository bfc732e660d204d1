"""Schema-driven fuzzing of a real orgd and robotd (schemathesis over their OpenAPI):
whatever the input, never a server error."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from flotilla.cluster import EXAMPLES, Cluster, eventually, json_of


@pytest.fixture(scope="module")
def daemons(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Cluster, str]]:
    cluster = Cluster(Path(tmp_path_factory.mktemp("fuzz")), secrets.token_urlsafe(12))
    cluster.add("org", "orgd", EXAMPLES / "org.toml")
    cluster.add("USV1", "robotd", EXAMPLES / "USV1.toml", connect_to="org")
    for daemon in cluster.daemons.values():  # every example reaches the routes (body limit on)
        daemon.extra_args = ["--api-rate", "0"]
    with cluster.running():
        org = cluster.client("org")
        chain_id = json_of(org.post("/chains", json={"name": "fuzz", "strategy": "market"}))[
            "chain_id"
        ]
        eventually(lambda: org.post(f"/chains/{chain_id}/share", json={"members": ["USV1"]}).status_code == 200,
                   timeout=30, interval=0.2, what="share")  # fmt: skip
        json_of(org.post(f"/chains/{chain_id}/mission", json={
            "regions": {"a": [0, 0]}, "roles": {"collector": ["sail", "waterCollector"]},
            "tasks": [{"id": "t1", "name": "collectWater", "region": "a", "role": "collector"}]}))  # fmt: skip
        eventually(lambda: httpx.get(f"{cluster.daemons['USV1'].url}/chains/{chain_id}").status_code == 200,
                   timeout=30, what="USV1 to join")  # fmt: skip
        yield cluster, chain_id


def _call(case: Any, daemons: tuple[Cluster, str]) -> None:
    cluster, chain_id = daemons
    if "chain_id" in (case.path_parameters or {}) and case.path_parameters["chain_id"][:1] != "!":
        case.path_parameters["chain_id"] = chain_id  # mostly a real chain, so deeper code runs
    case.call_and_validate(
        headers={"Authorization": f"Bearer {cluster.token}"}, checks=[not_a_server_error]
    )


@pytest.mark.parametrize("name", ["org", "USV1"])
def test_the_api_never_answers_with_a_server_error(daemons: tuple[Cluster, str], name: str) -> None:
    cluster, _ = daemons
    schema = schemathesis.openapi.from_url(f"{cluster.daemons[name].url}/openapi.json")
    schema = schema.exclude(path_regex="/events$").exclude(method="DELETE")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15
    for operation in operations:

        @settings(
            max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), database=None
        )
        @given(case=operation.as_strategy())
        def fuzz(case: Any) -> None:
            _call(case, daemons)

        fuzz()
