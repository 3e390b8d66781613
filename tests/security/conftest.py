"""Fixtures of the hostile-input tests: one real `refit serve` process per test module.

`hostile_server` (module scope) starts the API under uvicorn on a free loopback port, on SQLite,
with the production size limits (1 MiB JSON, 64 MiB uploads), and yields a `HostileServer`: its
base URL, the bootstrap admin key, and the `ApiServer` handle (log, process). After the module it
checks that the process is still alive: a hostile case that killed the server fails there even when
every request got an answer. Requests only ever go to this loopback server.

Use it from another module of this package as `def test_x(hostile_server): ...`; each module gets
its own process, so that one module's damage cannot hide in another's results.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import httpx
import pytest

from servers import ApiServer, start_api


@dataclass(frozen=True)
class HostileServer:
    """What a hostile-input test needs: where the server listens, an admin key, the process."""

    base_url: str
    admin_key: str
    server: ApiServer

    def client(self, key: str | None = None, timeout: float = 10) -> httpx.Client:
        """A client of the server, with `key` in X-API-Key when given; short timeouts by default."""
        headers = {"X-API-Key": key} if key else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)


@pytest.fixture(scope="module")
def hostile_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[HostileServer]:
    workdir = tmp_path_factory.mktemp("hostile")
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir, cad_prestart=True)
    yield HostileServer(server.base_url, server.admin_key, server)
    alive = server.process.poll() is None
    server.stop()
    assert alive, f"the server died under hostile input:\n{server.log()[-4000:]}"
