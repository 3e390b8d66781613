"""Fixtures of the API tests: real servers from tests/servers.py, and keys of each scope."""

from __future__ import annotations

import pytest

from servers import ApiServer, api_server, postgres_server  # noqa: F401  (fixtures)


@pytest.fixture(scope="session")
def keys(api_server: ApiServer) -> dict[str, str]:  # noqa: F811
    """One API key per scope, created through the API with the bootstrap admin key."""
    out = {"admin": api_server.admin_key}
    with api_server.client(api_server.admin_key) as c:
        for scope in ("read", "write"):
            r = c.post("/api/v1/keys", json={"scope": scope, "label": f"tests {scope}"})
            assert r.status_code == 201, r.text
            out[scope] = r.json()["key"]
    return out


@pytest.fixture()
def client(api_server: ApiServer, keys: dict[str, str]):  # noqa: F811
    with api_server.client(keys["write"]) as c:
        yield c
