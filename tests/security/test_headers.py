"""Security headers, the local API docs and 405s with Allow, on a real `refit serve` (issue 20)."""

from __future__ import annotations

import re

import pytest

from app.api.headers import API_CSP
from app.web.router import CSP, DOCS_CSP

pytestmark = pytest.mark.services

#: (method, path, key?, status, the CSP the answer carries)
ANSWERS = [
    ("GET", "/", False, 200, CSP),  # the dashboard keeps its own policy
    ("GET", "/static/style.css", False, 200, API_CSP),
    ("GET", "/static/js/api.js", False, 200, API_CSP),
    ("GET", "/static/no-such-file.js", False, 404, API_CSP),
    ("GET", "/vendor/plotly.min.js", False, 200, API_CSP),
    ("GET", "/docs", False, 200, DOCS_CSP),
    ("GET", "/openapi.json", False, 200, API_CSP),
    ("GET", "/api/v1/health", False, 200, API_CSP),
    ("GET", "/api/v1/nothing-here", False, 404, API_CSP),
    ("GET", "/api/v1/objects", False, 401, API_CSP),  # the gate's own answer
    ("GET", "/api/v1/objects", True, 200, API_CSP),
    ("GET", "/api/v1/objects/2147483647", True, 404, API_CSP),
    ("GET", "/api/v1/objects?limit=0", True, 422, API_CSP),
    ("POST", "/api/v1/health", False, 405, API_CSP),
]


@pytest.mark.parametrize(("method", "path", "with_key", "status", "csp"), ANSWERS)
def test_every_answer_has_the_security_headers(hostile_server, method, path, with_key, status, csp):
    with hostile_server.client(hostile_server.admin_key if with_key else None) as c:
        r = c.request(method, path)
    assert r.status_code == status, r.text[:300]
    assert r.headers["content-security-policy"] == csp
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "no-referrer"
    assert len(r.headers.get_list("content-security-policy")) == 1


def test_the_gates_413_has_them_too(hostile_server):
    with hostile_server.client(hostile_server.admin_key) as c:
        r = c.post("/api/v1/objects", content=b"[" * (2 << 20), headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert r.headers["x-content-type-options"] == "nosniff" and "frame-ancestors 'none'" in r.headers["content-security-policy"]


def test_the_docs_load_nothing_from_another_host(hostile_server):
    with hostile_server.client() as c:
        page = c.get("/docs")
        refs = re.findall(r'(?:src|href)="([^"]+)"', page.text)
        assert refs and all(ref.startswith("/") and not ref.startswith("//") for ref in refs), refs
        assert "<script>" not in page.text  # no inline script: the CSP allows 'self' only
        for ref in refs:
            asset = c.get(ref)
            assert asset.status_code == 200 and asset.content, ref
        assert "SwaggerUIBundle" in c.get("/docs/assets/swagger-ui-bundle.js").text
        assert c.get("/docs/assets/index.html").status_code == 404  # only the files the page uses
    assert "script-src 'self';" in DOCS_CSP and "http" not in DOCS_CSP


@pytest.mark.parametrize(("method", "path", "allow"), [
    ("GET", "/api/v1/objects/preview", "POST"),  # not matched as /objects/{object_id}
    ("DELETE", "/api/v1/objects/preview", "POST"),
    ("PUT", "/api/v1/objects/1", "DELETE, GET"),  # every route on the path, not only the first
    ("POST", "/api/v1/keys/1", "DELETE, GET"),
    ("PATCH", "/api/v1/objects", "GET, POST"),
    ("POST", "/api/v1/health", "GET"),
    ("POST", "/static/style.css", "GET, HEAD"),
    ("DELETE", "/", "GET"),
])
def test_405_names_the_allowed_methods_without_a_key_or_a_body_read(hostile_server, method, path, allow):
    with hostile_server.client() as c:
        r = c.request(method, path, content=b'"' + b'\\"' * 100_000, headers={"Content-Type": "application/json"})
    assert r.status_code == 405, r.text
    assert r.headers["allow"] == allow
    assert r.headers["content-type"].startswith("application/problem+json")


def test_a_made_up_cursor_gets_a_page(hostile_server):
    """What the schema admits as a cursor (up to 10 digits) is accepted; past every id, an empty page."""
    with hostile_server.client(hostile_server.admin_key) as c:
        for cursor in ("0", "0000000000", "2147483646", "9999999999"):
            r = c.get("/api/v1/objects", params={"cursor": cursor})
            assert r.status_code == 200, r.text
        assert c.get("/api/v1/objects", params={"cursor": "9999999999"}).json() == {"items": [], "next_cursor": None}
        assert c.get("/api/v1/objects", params={"cursor": "eyJhZnRlciI6IDEwfQ"}).status_code == 422
