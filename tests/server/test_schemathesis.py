"""Schemathesis against the OpenAPI schema of a live server, on SQLite and on PostgreSQL:
no input gives a 5xx."""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

EXAMPLES_PER_OPERATION = 8

# tus PATCH bodies are raw bytes under their own media type.
schemathesis.serializer.alias("application/offset+octet-stream", "application/octet-stream")


def test_no_server_errors(server_any_catalog):
    server = server_any_catalog
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10
    for operation in operations:
        _fuzz(operation, server)
    with server.client() as c:
        assert c.get("/healthz").status_code == 200


def _fuzz(operation, server) -> None:
    @given(case=operation.as_strategy())
    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def run(case):
        for token in (server.user_token, server.device_token, None):
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            case.call_and_validate(
                base_url=server.url, headers=headers, checks=[not_a_server_error]
            )

    run()


def test_schema_covers_the_api(server):
    with server.client() as c:
        paths = c.get("/openapi.json").json()["paths"]
    assert {"/api/v1/uploads", "/api/v1/uploads/{upload_id}", "/api/v1/sessions"} <= set(paths)
    assert {"head", "patch", "delete"} <= set(paths["/api/v1/uploads/{upload_id}"])
