"""Browser tests: Debian's headless Chromium driven by Playwright against `refit serve` on loopback.

The browser is the system one (/usr/bin/chromium, installed by scripts/test-deps.sh); Playwright
never downloads one. Every page records console errors, uncaught exceptions and any request that
leaves the server's origin (the dashboard must work offline), and the tests assert on them.
Helpers are in harness.py; screenshots go to test-artifacts/screenshots/.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from servers import ApiServer, start_api
from suite_order import CAD_MODULES

REPO = Path(__file__).resolve().parents[2]

CHROMIUM = os.environ.get("REFIT_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "tests/browser" in str(item.fspath):
            item.add_marker(pytest.mark.browser)


@pytest.fixture(scope="session")
def browser():
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip(f"Chromium not found at {CHROMIUM}; install it with scripts/test-deps.sh")
    from playwright.sync_api import expect, sync_playwright

    # Playwright's 5 s default for `expect` is tight when Chromium, the server and its worker share 2 cores
    expect.set_options(timeout=20_000)
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium"), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def web_server(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiServer]:
    """`refit serve` on SQLite with a fresh store, one per test module (CAD workers started with it
    for the modules that upload CAD files)."""
    workdir = tmp_path_factory.mktemp("web")
    uploads_cad = Path(request.module.__file__).resolve().relative_to(REPO).as_posix() in CAD_MODULES
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir, cad_prestart=uploads_cad)
    yield server
    server.stop()
