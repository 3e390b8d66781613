"""The content-addressed store on its own: digests, atomic writes, verification, no escape."""

from __future__ import annotations

import hashlib
import io

import pytest

from app.registry.store import ArtefactCorrupted, ArtefactNotFound, InvalidDigest, LocalArtefactStore


def test_put_get_roundtrip_and_dedup(tmp_path):
    store = LocalArtefactStore(tmp_path)
    data = b"weights" * 1000
    first = store.put(io.BytesIO(data))
    assert first.digest == hashlib.sha256(data).hexdigest() and first.created and first.size_bytes == len(data)
    again = store.put(io.BytesIO(data))
    assert again.digest == first.digest and not again.created
    assert store.get(first.digest) == data
    assert list((tmp_path / "tmp").iterdir()) == []


def test_failed_validation_leaves_no_file(tmp_path):
    store = LocalArtefactStore(tmp_path)

    def refuse(path):
        assert path.read_bytes() == b"abc"  # the validator sees the complete bytes
        raise ValueError("no")

    with pytest.raises(ValueError):
        store.put(io.BytesIO(b"abc"), validate=refuse)
    assert [p for p in tmp_path.rglob("*") if p.is_file() and p.suffix != ".lock"] == []  # the locks are made at start


def test_corruption_is_detected_on_read(tmp_path):
    store = LocalArtefactStore(tmp_path)
    put = store.put(io.BytesIO(b"original bytes"))
    path = store.path(put.digest)
    path.write_bytes(b"tampered bytes")
    with pytest.raises(ArtefactCorrupted):
        store.get(put.digest)


@pytest.mark.parametrize("name", ["../../etc/passwd", "/etc/passwd", "a" * 63, "A" * 64, "g" * 64, "", "..", "ab/../" + "a" * 58, "a" * 64 + "\x00"])
def test_names_cannot_leave_the_store(tmp_path, name):
    store = LocalArtefactStore(tmp_path)
    for op in (store.get, store.exists, store.path, lambda digest: store.delete_unclaimed(digest, claimed_before=0)):
        with pytest.raises(InvalidDigest):
            op(name)


def test_missing_artefact(tmp_path):
    with pytest.raises(ArtefactNotFound):
        LocalArtefactStore(tmp_path).get("0" * 64)


def test_refit_store_verify_reports_corrupted_and_missing(tmp_path):
    import json
    import os
    import subprocess
    import sys

    from app.registry.db import Database
    from app.registry.migrate import upgrade
    from app.registry.models import Artefact

    url = f"sqlite:///{tmp_path / 'v.sqlite3'}"
    upgrade(url)
    store = LocalArtefactStore(tmp_path / "store")
    good, bad = store.put(io.BytesIO(b"good" * 100)), store.put(io.BytesIO(b"bad" * 100))
    gone = hashlib.sha256(b"gone").hexdigest()
    db = Database(url)
    with db.session() as s:
        s.add_all([Artefact(digest=d, size_bytes=1, media_type="x") for d in (good.digest, bad.digest, gone)])
        s.commit()
    db.dispose()
    env = {**os.environ, "REFIT_DATABASE_URL": url, "REFIT_STORE_DIR": str(tmp_path / "store")}

    def verify() -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "app.cli", "store", "verify"], env=env, capture_output=True,
                              text=True, timeout=120, cwd=tmp_path)

    path = store.path(bad.digest)
    path.write_bytes(b"bad" * 99 + b"BAD")
    done = verify()
    assert done.returncode == 1, done.stderr
    assert json.loads(done.stdout) == {"checked": 2, "corrupted": [bad.digest], "missing": [gone]}
    path.write_bytes(b"bad" * 100)
    store.put(io.BytesIO(b"gone"))
    done = verify()
    assert done.returncode == 0 and json.loads(done.stdout)["checked"] == 3, done.stdout + done.stderr


def test_stale_temporaries_are_removed(tmp_path):
    import os
    import time

    store = LocalArtefactStore(tmp_path)
    old, new = store.tmp / "put-old", store.tmp / "put-new"
    old.write_bytes(b"x")
    new.write_bytes(b"y")
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    assert store.remove_stale_temporaries(3600) == 1
    assert [p.name for p in store.tmp.iterdir()] == ["put-new"]
