"""A schema check of the live OpenAPI document with schemathesis (bounded in count and time).

Every documented operation is called with requests generated from the
schema (hypothesis, a few examples each); whatever they hold, the server must
never answer 5xx, and its answers must match the documented status codes,
content types and body schemas. schemathesis' own pytest plugin is not used
(it does not load under the pytest this project pins); its Python API is.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from service_harness import Server, shared_server  # noqa: F401  (fixture)

schemathesis = pytest.importorskip("schemathesis")
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]
EXAMPLES = 10


def test_live_openapi_document(shared_server: Server) -> None:
    schema = schemathesis.openapi.from_url(shared_server.url + "/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    names = {f"{op.method.upper()} {op.path}" for op in operations}
    assert {"POST /v1/jobs", "GET /v1/jobs/{job_id}", "DELETE /v1/jobs/{job_id}"} <= names
    for op in operations:

        @given(case=op.as_strategy())
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            database=None,
            phases=[Phase.explicit, Phase.generate],
            suppress_health_check=list(HealthCheck),
        )
        def check(case) -> None:
            case.call_and_validate(base_url=shared_server.url, checks=CHECKS, timeout=30)

        check()
    with shared_server.client() as http:
        assert http.get("/healthz").status_code == 200
