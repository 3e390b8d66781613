"""The JSON gate against hostile bodies (issue 20): linear time, every JSON content type, before nothing.

Against a real `refit serve` (the `hostile_server` fixture): each hostile body gets its 4xx within
`ANSWER_S` while a concurrent /health answers within `HEALTH_S`; deep JSON is a 422 whatever the
Content-Type says. A property test checks `json_depth` against two references on small documents.
"""

from __future__ import annotations

import json
import threading
import time

import httpx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.api.limits import MAX_JSON_DEPTH, json_depth

pytestmark = pytest.mark.services

ANSWER_S = 5.0
HEALTH_S = 1.0
#: An unterminated string of escaped quotes, just under the 1 MiB limit: the regex-based depth
#: check took about two hours on it (10 s at 40 kB, growing with the square of the size).
QUADRATIC = ('"' + '\\"' * 500_000).encode()
#: 4,000 levels: past Python's recursion limit, so an unchecked parse is a RecursionError (500).
DEEP = b'{"name": "deep", "section": ' + b"[" * 4000 + b"]" * 4000 + b"}"


def _while_health(base_url: str, send) -> tuple[httpx.Response, float, float]:  # noqa: ANN001
    """(the hostile answer, its seconds, /health's seconds meanwhile): /health starts once the
    hostile request is on its way."""
    out: dict[str, object] = {}

    def hostile() -> None:
        start = time.monotonic()
        out["response"] = send()
        out["seconds"] = time.monotonic() - start

    thread = threading.Thread(target=hostile)
    thread.start()
    time.sleep(0.2)
    start = time.monotonic()
    health = httpx.get(f"{base_url}/api/v1/health", timeout=10)
    health_s = time.monotonic() - start
    thread.join(30)
    assert not thread.is_alive(), "the hostile request got no answer within 30 s"
    assert health.status_code == 200
    return out["response"], out["seconds"], health_s  # type: ignore[return-value]


@pytest.mark.parametrize(("path", "with_key", "status"), [
    ("/nothing-here", False, 404),  # no route: the body is never read
    ("/api/v1/health", False, 405),  # a public path, the wrong method: 405 before the body
    ("/api/v1/objects", False, 401),  # a key is needed: 401 before the body
    ("/api/v1/objects", True, 422),  # read and checked in linear time: not JSON
    ("/api/v1/objects/preview", True, 422),
])
def test_the_quadratic_body_is_answered_at_once(hostile_server, path, with_key, status):
    headers = {"Content-Type": "application/json", **({"X-API-Key": hostile_server.admin_key} if with_key else {})}
    r, seconds, health_s = _while_health(
        hostile_server.base_url,
        lambda: httpx.post(f"{hostile_server.base_url}{path}", content=QUADRATIC, headers=headers, timeout=30))
    assert r.status_code == status, r.text[:500]
    assert seconds < ANSWER_S, f"{path}: {seconds:.1f} s"
    assert health_s < HEALTH_S, f"/health took {health_s:.2f} s meanwhile"


@pytest.mark.parametrize("ctype", ["application/json", "text/json", "application/merge-patch+json", None])
@pytest.mark.parametrize("path", ["/api/v1/objects", "/api/v1/objects/preview", "/api/v1/controllers",
                                  "/ui/section-preview.svg"])
def test_deep_json_is_422_whatever_its_content_type(hostile_server, ctype, path):
    headers = {"X-API-Key": hostile_server.admin_key, **({"Content-Type": ctype} if ctype else {})}
    with hostile_server.client() as c:
        r = c.post(path, content=DEEP, headers=headers)
    assert r.status_code == 422, r.text[:500]
    assert r.json()["errors"] == [{"field": "(body)", "reason": f"nested deeper than {MAX_JSON_DEPTH} levels"}]


def test_two_content_types_are_refused(hostile_server):
    """The gate and the app must see the same type (multipart for one, JSON for the other would skip the check)."""
    headers = [("X-API-Key", hostile_server.admin_key), ("Content-Type", "application/json"),
               ("Content-Type", "multipart/form-data; boundary=x")]
    with hostile_server.client() as c:
        r = c.post("/api/v1/objects", content=DEEP, headers=headers)
    assert r.status_code == 400, r.text


def test_the_server_still_serves(hostile_server):
    with hostile_server.client(hostile_server.admin_key) as c:
        assert c.get("/api/v1/health").status_code == 200
        assert c.get("/api/v1/objects").status_code == 200


def _sequential_depth(text: str) -> int:
    """The obvious byte-at-a-time scanner: the semantics `json_depth` vectorises."""
    depth = deepest = 0
    in_string = False
    i = 0
    while i < len(text):
        c = text[i]
        if c == "\\":
            i += 2
            continue
        if c == '"':
            in_string = not in_string
        elif not in_string and c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif not in_string and c in "]}":
            depth -= 1
            if depth < 0:
                break
        i += 1
    return deepest


def _nesting(value: object) -> int:
    """How deep a parsed JSON value nests arrays and objects (iteratively, like the check)."""
    deepest, todo = 0, [(value, 0)]
    while todo:
        item, depth = todo.pop()
        if isinstance(item, (list, dict)):
            depth += 1
            deepest = max(deepest, depth)
            todo.extend((v, depth) for v in (item.values() if isinstance(item, dict) else item))
    return deepest


#: Strings full of what confuses a scanner: quotes, backslashes, brackets, control characters.
TRICKY = st.text(alphabet=st.sampled_from('"\\[]{}abc \n\t\x01é'), max_size=12)
DOCUMENTS = st.recursive(
    st.none() | st.booleans() | st.integers() | TRICKY,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(TRICKY, inner, max_size=4),
    max_leaves=30,
)


@settings(max_examples=400, deadline=None)
@given(DOCUMENTS, st.booleans())
def test_depth_of_valid_json_is_its_nesting(document, ascii_only):
    raw = json.dumps(document, ensure_ascii=ascii_only).encode()
    assert json_depth(raw) == _nesting(document)


@settings(max_examples=600, deadline=None)
@given(st.text(alphabet=st.sampled_from('"\\[]{}a, :'), max_size=60))
def test_depth_of_any_text_is_the_sequential_scanners(text):
    assert json_depth(text.encode()) == _sequential_depth(text)
