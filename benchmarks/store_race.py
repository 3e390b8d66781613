"""Racing uploads of one new agent (issue 31, item 1): how many committed agent files the store loses.

REFIT_BENCH_ROUNDS rounds (30) of tests/security/racing.py's race: the same new agent uploaded twice at
once, one request failing late (an object that does not exist: 422, 404 since step 19, after its files
were written). Before step 19 the failing request deleted the files it had created, because no artefact
row referenced them yet, while the other was between its store write and its commit: that controller was
committed and its agent then answered 500 ("registered but missing from the store"). Also the status of
one upload whose actor is all NaN (item 4: 201 before, 422 now).

One `refit serve` process (SQLite in a temporary folder, no worker), started as the tests start it,
from the checkout in REFIT_BENCH_CHECKOUT (default: this one), so the same script measures the code
before and after:

    .venv/bin/python -m benchmarks store_race
    REFIT_BENCH_CHECKOUT=/tmp/refit-before .venv/bin/python -m benchmarks store_race

Only loopback, only this process's own server; the rounds are bounded.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the tests' real-server helpers and inputs
import numpy as np  # noqa: E402
from safetensors.numpy import load, save  # noqa: E402

from api.helpers import cuboid, weights  # noqa: E402
from security.racing import race, upload  # noqa: E402
from servers import start_api  # noqa: E402

ROUNDS = int(os.environ.get("REFIT_BENCH_ROUNDS", "30"))


def main() -> None:
    checkout = Path(os.environ.get("REFIT_BENCH_CHECKOUT", str(REPO))).resolve()
    with tempfile.TemporaryDirectory(prefix="refit-store-race-") as tmp:
        workdir = Path(tmp)
        server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir, cwd=checkout)
        try:
            with httpx.Client(base_url=server.base_url, headers={"X-API-Key": server.admin_key}, timeout=30) as c:
                object_id = c.post("/api/v1/objects", json=cuboid()).json()["id"]
                all_nan = save({k: np.full_like(v, np.nan) for k, v in load(weights(1)).items()})
                nan_status = upload(c, object_id, all_nan, weights(2, "critic")).status_code
            figures = race(server.base_url, server.admin_key, object_id, ROUNDS, seed=1000)
        finally:
            server.stop()
    label = "this checkout" if checkout == REPO else checkout.name
    print(f"{label}: {figures.rounds} rounds, {figures.committed} committed (201), {figures.refused} refused, "
          f"{figures.lost} of {figures.agent_files} agent files lost; other answers: {figures.other_answers or 'none'}; "
          f"an all-NaN actor: {nan_status}")
    print(json.dumps({"checkout": label, **{k: v for k, v in asdict(figures).items() if k != "controller_ids"},
                      "all_nan_actor_status": nan_status}))


if __name__ == "__main__":
    main()
