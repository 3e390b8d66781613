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
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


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
    for op in (store.get, store.exists, store.delete, store.path):
        with pytest.raises(InvalidDigest):
            op(name)


def test_missing_artefact(tmp_path):
    with pytest.raises(ArtefactNotFound):
        LocalArtefactStore(tmp_path).get("0" * 64)
