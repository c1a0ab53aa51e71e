"""Property-based run of the OpenAPI schema against the live server: no 5xx, no response outside it.

schemathesis' pytest plugin does not run under pytest 9 here (it reads a removed node attribute), so
each operation is driven with hypothesis directly from ``APIOperation.as_strategy()``.
"""

from __future__ import annotations

import os

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import checks

from service.app import create_app
from service.settings import Settings
from tests.helpers.service import auth

MAX_EXAMPLES = int(os.environ.get("PRFUSION_SCHEMATHESIS_EXAMPLES", "20"))  # raise it for a longer hunt
CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
    checks.response_headers_conformance,
]
OPERATIONS = [
    (method.upper(), path)
    for path, item in create_app(Settings()).openapi()["paths"].items()
    for method in item
    if method in {"get", "put", "post", "delete"}
]


@pytest.fixture(scope="module")
def api_schema(live):
    schema = schemathesis.openapi.from_url(f"{live.url}/openapi.json")
    return schema


@pytest.mark.parametrize(("method", "path"), OPERATIONS)
def test_operation_conforms_to_its_schema(api_schema, live, method, path):
    operation = api_schema[path][method]

    @given(case=operation.as_strategy())
    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def run(case):
        case.call_and_validate(base_url=live.url, headers=auth("admin"), checks=CHECKS, timeout=30)

    run()


def test_schema_documents_problem_json(live):
    spec = httpx.get(f"{live.url}/openapi.json").json()
    query = spec["paths"]["/v1/query"]["post"]
    assert "application/problem+json" in query["responses"]["422"]["content"]
    assert "multipart/form-data" in query["requestBody"]["content"]
    assert spec["components"]["schemas"]["QueryResponse"]["properties"]["results"]
    assert len(OPERATIONS) >= 17
