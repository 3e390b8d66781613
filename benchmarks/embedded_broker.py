"""Step 5: the cost of the embedded broker's atomic message files (workers/broker.py) against kombu's
own filesystem transport, in the same run: publish and consume N Celery-sized messages through each.

A job sends a handful of messages (one `advance`, one part per source, one `advance` again), so the
figure that matters is milliseconds per message against a stage that runs for seconds.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from kombu import Connection

from workers.celery_app import EMBEDDED_TRANSPORT, embedded_broker_options

MESSAGES = 500
PAYLOAD = {"job_id": 12345, "source_id": 6, "pad": "x" * 600}  # about a Celery task message's size


def _round_trip(transport: str, folder: Path) -> tuple[float, float]:
    """Seconds per message to publish, then to consume, MESSAGES messages through `transport`."""
    with Connection("filesystem://", transport=transport, transport_options=embedded_broker_options(folder)) as conn:
        q = conn.SimpleQueue(f"bench-{folder.name}")
        t0 = time.perf_counter()
        for _ in range(MESSAGES):
            q.put(PAYLOAD)
        t1 = time.perf_counter()
        for _ in range(MESSAGES):
            q.get(timeout=5).ack()
        t2 = time.perf_counter()
    return (t1 - t0) / MESSAGES, (t2 - t1) / MESSAGES


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for label, transport in (("kombu filesystem (baseline)", "filesystem"), ("atomic (workers/broker.py)", EMBEDDED_TRANSPORT)):
            put_s, get_s = _round_trip(transport, Path(tmp) / label.split()[0])
            rows.append((label, put_s, get_s))
        base_put = rows[0][1]
        print(f"{MESSAGES} messages of about {len(str(PAYLOAD))} bytes; folder on {tmp}")
        print(f"{'transport':30s} {'publish ms/msg':>15s} {'consume ms/msg':>15s} {'publish x baseline':>19s}")
        for label, put_s, get_s in rows:
            print(f"{label:30s} {put_s * 1e3:15.3f} {get_s * 1e3:15.3f} {put_s / base_put:19.2f}")


if __name__ == "__main__":
    main()
