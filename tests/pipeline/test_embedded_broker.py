"""The embedded broker (workers/broker.py): atomic message files, and a worker that outlives a bad one."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import uuid

import pytest
from kombu import Connection

from pipeline.cluster import REPO
from servers import pid_alive, wait_until
from workers.celery_app import EMBEDDED_TRANSPORT, embedded_broker_options


def _queue_name() -> str:
    # kombu keeps declared exchanges per process, not per folder: a fresh name per test keeps one
    # test's bindings out of the next one's folder
    return f"q{uuid.uuid4().hex[:8]}"


def _connection(folder) -> Connection:
    return Connection("filesystem://", transport=EMBEDDED_TRANSPORT, transport_options=embedded_broker_options(folder))


def test_a_message_is_invisible_until_it_is_whole(tmp_path, monkeypatch):
    """Until the written file is renamed into place a consumer finds nothing; afterwards, the message."""
    name = _queue_name()
    with _connection(tmp_path) as producer_conn, _connection(tmp_path) as consumer_conn:
        inbox = consumer_conn.SimpleQueue(name)
        seen_mid_write = []
        real_replace = os.replace

        def look_then_replace(src, dst) -> None:  # the file is written, not yet renamed into place
            try:
                seen_mid_write.append(inbox.get(block=False).payload)
            except queue.Empty:
                seen_mid_write.append(None)
            real_replace(src, dst)

        monkeypatch.setattr(os, "replace", look_then_replace)
        producer_conn.SimpleQueue(name).put({"job_id": 7})
        monkeypatch.setattr(os, "replace", real_replace)
        assert seen_mid_write == [None]
        assert inbox.get(timeout=1).payload == {"job_id": 7}
        assert not [p for p in (tmp_path / "queue").iterdir() if p.name.endswith(".partial")]


def test_an_unreadable_message_is_dropped_and_the_next_one_delivered(tmp_path):
    name = _queue_name()
    with _connection(tmp_path) as conn:
        inbox = conn.SimpleQueue(name)
        (tmp_path / "queue" / f"0_truncated.{name}.msg").write_bytes(b'{"body": "eyJ')  # sorts before any new message
        inbox.put({"job_id": 8})
        assert inbox.get(timeout=1).payload == {"job_id": 8}
        assert not list((tmp_path / "queue").glob(f"*.{name}.msg"))


@pytest.mark.slow
def test_a_worker_outlives_an_empty_message_file(tmp_path):
    """kombu's own transport ends the worker process on this file (JSONDecodeError); ours logs and goes on."""
    env = {**os.environ, "REFIT_DATABASE_URL": f"sqlite:///{tmp_path / 'refit.sqlite3'}", "REFIT_BROKER_URL": "",
           "REFIT_DATA_DIR": str(tmp_path / "data"), "REFIT_STORE_DIR": str(tmp_path / "store")}
    subprocess.run([sys.executable, "-m", "app.cli", "db", "upgrade"], env=env, cwd=REPO, check=True, capture_output=True)
    log_path = tmp_path / "worker.log"
    with open(log_path, "wb") as log:
        worker = subprocess.Popen([sys.executable, "-m", "app.cli", "worker", "--name", "t@%h", "--loglevel", "INFO"],
                                  env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)

    def log_text() -> str:
        return log_path.read_text(errors="replace")

    try:
        assert wait_until(lambda: " ready." in log_text()), log_text()[-3000:]
        (tmp_path / "data" / "broker" / "queue" / "1_empty.refit.msg").write_bytes(b"")
        assert wait_until(lambda: "dropped an unreadable message of queue refit" in log_text(), timeout=60), log_text()[-3000:]
        assert pid_alive(worker.pid), log_text()[-3000:]
    finally:
        worker.terminate()
        worker.wait(30)
