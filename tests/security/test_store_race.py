"""Nothing stored is lost under concurrent writes (issue 31, items 1 and 4's non-finite weights).

Two uploads of the same new agent at once, one failing late (an object that does not exist): the failing
request used to delete the files it had created while the other was between its store write and its
commit (30 rounds: 12 to 17 of 60 committed agent files lost). Now no request deletes a file; the store's
garbage collection (app/registry/gc.py) reclaims unreferenced files older than a grace period, under a
lock. Against one real `refit serve` process (SQLite, loopback, no worker) and its database and store,
with the collection called in this process, as `refit store gc` and a worker call it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load, save

from api.helpers import cuboid, weights
from app.registry.db import Database
from app.registry.finite_weights import TensorScan, scan_tensors
from app.registry.gc import GcReport, collect_garbage, collection_lock
from app.registry.migrate import upgrade
from app.registry.store import LocalArtefactStore
from security.racing import MISSING_OBJECT_ID, MISSING_OBJECT_STATUSES, race, upload
from servers import postgres_server, start_api  # noqa: F401  (postgres_server: a fixture)

pytestmark = pytest.mark.services

REPO = Path(__file__).resolve().parents[2]
HOUR = 3600.0


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """The server, an object to attach controllers to, and the server's database and store, opened here."""
    workdir = tmp_path_factory.mktemp("store-race")
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir)
    import httpx

    client = httpx.Client(base_url=server.base_url, headers={"X-API-Key": server.admin_key}, timeout=60)
    object_id = client.post("/api/v1/objects", json=cuboid()).json()["id"]
    db = Database(server.database_url)
    try:
        yield server, client, object_id, db, LocalArtefactStore(server.store_dir)
    finally:
        db.dispose()
        client.close()
        alive = server.process.poll() is None
        server.stop()
        assert alive, server.log()[-4000:]


def _backdate(store: LocalArtefactStore, digest: str, seconds: float) -> None:
    past = time.time() - seconds
    os.utime(store.path(digest), (past, past))


def _orphan(store: LocalArtefactStore, seed: int, age_s: float = 0.0) -> str:
    """What a request killed between its store write and its commit leaves: a file no row references."""
    digest = store.put(io.BytesIO(weights(seed))).digest
    if age_s:
        _backdate(store, digest, age_s)
    return digest


def _downloads(client, controller_id: int) -> bool:
    return all(client.get(f"/api/v1/controllers/{controller_id}/agent", params={"part": p}).status_code == 200
               for p in ("actor", "critic"))


def test_racing_uploads_of_one_agent_lose_no_committed_file(served):
    server, client, object_id, db, store = served
    figures = race(server.base_url, server.admin_key, object_id, rounds=12, seed=10_000)
    assert (figures.committed, figures.refused, figures.other_answers) == (12, 12, [])
    assert figures.lost == 0, f"{figures.lost} of {figures.agent_files} committed agent files lost"
    # the failed requests' files are the committed ones' (the same bytes): the collection keeps them all,
    # even with no grace at all once nothing writes
    report = collect_garbage(db, store, grace_s=0)
    assert report.ran and report.deleted == 0 and report.kept_referenced == report.scanned
    assert all(_downloads(client, cid) for cid in figures.controller_ids)


def test_a_kill_between_write_and_commit_leaves_an_orphan_only_the_collection_deletes_after_the_grace(served):
    _, client, object_id, db, store = served
    kept = upload(client, object_id, weights(20_001), weights(20_002, "critic"))
    assert kept.status_code == 201, kept.text
    for part in ("actor", "critic"):  # referenced files are kept whatever their age
        _backdate(store, kept.json()["agent"][part]["digest"], 2 * HOUR)
    old, young = _orphan(store, 20_003, age_s=2 * HOUR), _orphan(store, 20_004)
    size = store.path(old).stat().st_size

    dry = collect_garbage(db, store, grace_s=HOUR, dry_run=True)
    assert dry.ran and dry.dry_run and dry.deleted >= 1 and store.exists(old)
    report = collect_garbage(db, store, grace_s=HOUR)
    assert report.deleted == dry.deleted and report.bytes_freed >= size and report.kept_young >= 1
    assert not store.exists(old) and store.exists(young)
    assert _downloads(client, kept.json()["id"])
    # the young orphan goes only once it is older than the grace period
    _backdate(store, young, 2 * HOUR)
    assert collect_garbage(db, store, grace_s=HOUR).deleted == 1 and not store.exists(young)


def test_an_old_orphan_uploaded_again_is_claimed_before_its_commit(served):
    """The window the grace period alone cannot cover: the bytes of an old orphan are uploaded again, and the
    collection runs between that upload's store write (which found the file there) and its commit."""
    _, client, object_id, db, store = served
    actor, critic = weights(30_001), weights(30_002, "critic")
    digests = [store.put(io.BytesIO(b)).digest for b in (actor, critic)]
    for d in digests:
        _backdate(store, d, 2 * HOUR)
    for b in (actor, critic):  # the second upload's store write: the files exist, so it claims them
        assert not store.put(io.BytesIO(b)).created
    report = collect_garbage(db, store, grace_s=HOUR)  # before its commit: nothing references them yet
    assert report.ran and all(store.exists(d) for d in digests)
    r = upload(client, object_id, actor, critic)  # ... and the commit
    assert r.status_code == 201 and _downloads(client, r.json()["id"])


def test_a_collection_beside_uploads_loses_none_and_reclaims_the_failed_ones_later(served):
    """Collections run back to back while good and failing uploads of distinct agents go on: the grace period
    (far above an upload's write-to-commit time) spares every file of an upload in flight."""
    _, client, object_id, db, store = served
    answers: dict[str, list] = {"good": [], "bad": []}
    done = threading.Event()

    def uploads() -> None:
        try:
            for i in range(8):
                answers["good"].append(upload(client, object_id, weights(40_000 + i), weights(41_000 + i, "critic")))
                answers["bad"].append(upload(client, MISSING_OBJECT_ID, weights(42_000 + i), weights(43_000 + i, "critic")))
        finally:
            done.set()

    thread = threading.Thread(target=uploads)
    thread.start()
    reports: list[GcReport] = []
    while not done.is_set() and len(reports) < 500:
        reports.append(collect_garbage(db, store, grace_s=60))
    thread.join(60)
    assert [r.status_code for r in answers["good"]] == [201] * 8
    assert all(r.status_code in MISSING_OBJECT_STATUSES for r in answers["bad"]) and len(answers["bad"]) == 8
    assert reports and all(r.ran for r in reports) and sum(r.deleted for r in reports) == 0
    assert all(_downloads(client, r.json()["id"]) for r in answers["good"])
    # an hour later the 16 files of the failed uploads are what the collection deletes, and only them
    failed = {hashlib.sha256(b).hexdigest() for i in range(8) for b in (weights(42_000 + i), weights(43_000 + i, "critic"))}
    good = {r.json()["agent"][p]["digest"] for r in answers["good"] for p in ("actor", "critic")}
    assert len(failed) == len(good) == 16 and all(store.exists(d) for d in failed | good)
    for d in failed | good:
        _backdate(store, d, 2 * HOUR)
    before = {f.digest for f in store.files()}
    report = collect_garbage(db, store, grace_s=HOUR)
    gone = before - {f.digest for f in store.files()}
    assert failed <= gone and not gone & good and report.deleted == len(gone)
    assert all(_downloads(client, r.json()["id"]) for r in answers["good"])


def test_one_collection_at_a_time_and_the_cli_reports(served):
    server, _, _, db, store = served
    with collection_lock(db, store) as held:
        assert held
        assert collect_garbage(db, store, grace_s=HOUR) == GcReport(
            ran=False, dry_run=False, grace_s=HOUR, scanned=0, kept_referenced=0, kept_young=0, deleted=0, bytes_freed=0)
    orphan = _orphan(store, 50_001, age_s=2 * HOUR)
    env = {**os.environ, "REFIT_DATABASE_URL": server.database_url, "REFIT_STORE_DIR": str(server.store_dir)}
    out = subprocess.run([sys.executable, "-m", "app.cli", "store", "gc", "--dry-run"], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["ran"] and report["dry_run"] and report["deleted"] == 1 and report["grace_s"] == HOUR
    assert store.exists(orphan)


def test_the_collection_holds_a_postgresql_advisory_lock(postgres_server, tmp_path):
    url = postgres_server.create_database("store_gc")
    upgrade(url)
    db, store = Database(url), LocalArtefactStore(tmp_path / "store")
    try:
        old = _orphan(store, 60_001, age_s=2 * HOUR)
        with collection_lock(db, store) as held:  # another worker's collection
            assert held and not collect_garbage(db, store, grace_s=HOUR).ran
        report = collect_garbage(db, store, grace_s=HOUR)
        assert report.ran and report.deleted == 1 and not store.exists(old)
    finally:
        db.dispose()


def test_the_worker_runs_the_collection_from_its_reaper_thread(monkeypatch):
    import types

    import workers.tasks as tasks

    ran = threading.Event()
    monkeypatch.setattr(tasks, "context", lambda: types.SimpleNamespace(db=None))
    monkeypatch.setattr(tasks.presence, "beat", lambda *a: None)
    monkeypatch.setattr(tasks.runner, "reap", lambda ctx: [])
    monkeypatch.setattr(tasks.runner, "clean_up", lambda ctx: {})
    monkeypatch.setattr(tasks, "_collect_store_garbage", ran.set)
    stop = threading.Event()
    stop.set()  # one round, then the loop returns
    tasks._reaper_loop(stop)
    assert ran.wait(10)


# --------------------------------------------------------------------------- non-finite weights


def _bf16(values: np.ndarray) -> bytes:
    """A one-tensor safetensors file of BF16 (which numpy lacks): the upper halves of the float32 bits."""
    data = (values.astype(np.float32).view(np.uint32) >> 16).astype("<u2").tobytes()
    header = json.dumps({"0.weight": {"dtype": "BF16", "shape": [values.size], "data_offsets": [0, len(data)]}}).encode()
    return len(header).to_bytes(8, "little") + header + data


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, "bf16"])
def test_nonfinite_tensors_are_found_in_every_float_dtype(dtype):
    for bad in (np.nan, np.inf, -np.inf):
        values = np.linspace(-1, 1, 300_000)  # several chunks at float64; the bad value in the last one
        clean = _bf16(values) if dtype == "bf16" else save({"a": np.zeros(3, dtype), "0.weight": values.astype(dtype)})
        values[-1] = bad
        dirty = _bf16(values) if dtype == "bf16" else save({"a": np.zeros(3, dtype), "0.weight": values.astype(dtype)})
        assert scan_tensors(io.BytesIO(clean)) == TensorScan(None, [])
        stream = io.BytesIO(dirty)
        assert scan_tensors(stream) == TensorScan(None, ["0.weight"]) and stream.tell() == 0


def _poisoned(seed: int, part: str, value: float) -> bytes:
    tensors = load(weights(seed, part))
    name = sorted(tensors)[0]
    tensors[name] = tensors[name].copy()
    tensors[name].flat[3] = value
    return save(tensors)


def test_nonfinite_weights_are_refused_at_upload_naming_the_part(served):
    _, client, object_id, _, store = served
    before = sorted(f.digest for f in store.files())
    nan_actor = _poisoned(70_001, "actor", float("nan"))
    r = upload(client, object_id, nan_actor, weights(70_002, "critic"))
    assert r.status_code == 422, r.text
    assert [e["field"] for e in r.json()["errors"]] == ["actor"] and "NaN or infinite" in r.json()["detail"]
    r = upload(client, object_id, nan_actor, _poisoned(70_003, "critic", float("-inf")))
    assert r.status_code == 422 and [e["field"] for e in r.json()["errors"]] == ["actor", "critic"]
    all_nan = save({k: np.full_like(v, np.nan) for k, v in load(weights(70_004)).items()})
    r = upload(client, object_id, all_nan, weights(70_005, "critic"))
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "actor"
    assert sorted(f.digest for f in store.files()) == before  # refused before anything was stored
