"""The embedded broker: kombu's filesystem transport with atomic message files.

Written here because kombu's own transport (5.7) has a race that kills workers: its `_put` creates
the message file under its final name and only then writes the payload, and its `_get` takes any
file with the queue's name without looking at locks. A consumer that lists the folder between the
two reads an empty file, and the JSON decode error ends the whole Celery worker process (the likely
cause of a CI run whose only worker died and left its jobs `queued`). Here a message is written
whole under a name the consumer skips, then renamed into place (atomic within one folder), and a
message that still cannot be decoded is logged and dropped instead of ending the worker: the reaper
re-sends a job whose message was lost (`queued_redispatch_s`).
"""

from __future__ import annotations

import logging
import os
import uuid
from time import monotonic

from kombu.exceptions import ChannelError
from kombu.transport import filesystem
from kombu.utils.encoding import str_to_bytes
from kombu.utils.json import dumps

log = logging.getLogger("refit.broker")


class Channel(filesystem.Channel):
    def _put(self, queue: str, payload: dict, **kwargs) -> None:
        # Same name scheme as kombu's (arrival order, then a uuid), so that its `_get` finds it.
        name = f"{int(round(monotonic() * 1000))}_{uuid.uuid4()}.{queue}.msg"
        final = os.path.join(self.data_folder_out, name)
        # A leading dot and a suffix: `_get` matches the text after the first dot against
        # "<queue>.msg", which this name does not have.
        partial = os.path.join(self.data_folder_out, f".{name}.partial")
        try:
            with open(partial, "wb") as f:
                f.write(str_to_bytes(dumps(payload)))
            # No fsync: the database is the source of truth, and a message lost in a power cut is sent
            # again by the reaper; an fsync made publishing 9x and consuming 2.7x slower (benchmarks).
            os.replace(partial, final)
        except OSError as exc:
            raise ChannelError(f"Cannot add file {final!r} to directory") from exc

    def _get(self, queue: str) -> dict:
        while True:  # kombu's `_get` raises Empty when no file is left
            try:
                return super()._get(queue)
            except ValueError as exc:  # the file was consumed; its content was not JSON
                log.error("dropped an unreadable message of queue %s: %s", queue, exc)


class Transport(filesystem.Transport):
    Channel = Channel
