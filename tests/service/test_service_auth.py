"""401 without or with an unknown token, 403 below the route's role, for every route that needs one."""

from __future__ import annotations

import pytest

from tests.helpers.service import TOKENS, auth

# (method, path, minimum role)
PROTECTED = [
    ("GET", "/v1/info", "reader"),
    ("PUT", "/v1/rigs/r1", "operator"),
    ("GET", "/v1/rigs/r1", "reader"),
    ("POST", "/v1/places", "operator"),
    ("POST", "/v1/places/batch", "operator"),
    ("GET", "/v1/places/p1", "reader"),
    ("GET", "/v1/places", "reader"),
    ("DELETE", "/v1/places/p1", "operator"),
    ("GET", "/v1/sections", "reader"),
    ("DELETE", "/v1/sections/s1", "operator"),
    ("POST", "/v1/query", "reader"),
    ("POST", "/v1/query/batch", "reader"),
    ("POST", "/v1/query/descriptor", "reader"),
    ("POST", "/v1/descriptors", "reader"),
    ("POST", "/v1/admin/snapshot", "admin"),
    ("POST", "/v1/admin/rebuild", "admin"),
    ("GET", "/v1/whoami", "reader"),
    ("GET", "/v1/stats", "reader"),
    ("GET", "/v1/places/p1/thumbnail", "reader"),
]
LOWER = {"reader": [], "operator": ["reader"], "admin": ["reader", "operator"]}


def _assert_problem(response, status: int) -> None:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["status"] == status and body["title"] and body["detail"] and body["type"]


@pytest.mark.parametrize(("method", "path", "role"), PROTECTED)
def test_missing_and_unknown_tokens_are_401(http, method, path, role):
    _assert_problem(http.request(method, path), 401)
    _assert_problem(http.request(method, path, headers={"Authorization": "Bearer not-a-key"}), 401)
    _assert_problem(http.request(method, path, headers={"Authorization": f"Basic {TOKENS['admin']}"}), 401)
    assert http.request(method, path).headers["www-authenticate"].startswith("Bearer")


@pytest.mark.parametrize(("method", "path", "role"), PROTECTED)
def test_lower_roles_are_403(http, method, path, role):
    for lower in LOWER[role]:
        response = http.request(method, path, headers=auth(lower))
        _assert_problem(response, 403)
        assert role in response.json()["detail"]


@pytest.mark.parametrize(("method", "path", "role"), PROTECTED)
def test_sufficient_role_passes_auth(http, method, path, role):
    status = http.request(method, path, headers=auth(role)).status_code
    assert status not in (401, 403)


def test_public_routes_need_no_token(http):
    assert http.get("/healthz").status_code == 200
    assert http.get("/readyz").status_code == 200
    assert http.get("/metrics").status_code == 200


def test_tokens_never_reach_the_logs(http, caplog):
    import logging

    with caplog.at_level(logging.DEBUG):
        http.get("/v1/info", headers=auth("admin"))
        http.get("/v1/info", headers={"Authorization": "Bearer wrong-secret-value"})
    text = "\n".join(str(r.__dict__) for r in caplog.records)
    assert "request" in text  # the access log did run
    assert TOKENS["admin"] not in text and "wrong-secret-value" not in text
