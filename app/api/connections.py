"""A deadline for each request head: uvicorn's HTTP protocol with a header read timeout.

uvicorn closes an idle keep-alive connection after `timeout_keep_alive`, but only once a response
has been sent, and any byte cancels that timer: a connection that never sends a request, or sends
half a header and stops, is held until the client goes (5,000 idle anonymous connections were held,
bounded only by the fd limit). `bounded_http_protocol(header_timeout_s)` gives uvicorn's protocol
(`AutoHTTPProtocol`: httptools where installed, else h11) a timer armed when the connection opens
and again after each answer; it is cancelled when a request's head is complete (the protocol starts
a new request cycle) and, when it fires first, the connection is closed. Bodies have their own
timeout in the request gate (app/api/limits.py, `body_timeout_s`), where the app reads them.
"""

from __future__ import annotations

import asyncio
from typing import Any

from uvicorn.protocols.http.auto import AutoHTTPProtocol


def bounded_http_protocol(header_timeout_s: float) -> type[asyncio.Protocol]:
    """uvicorn's HTTP protocol class whose connections close when a request head takes longer than
    `header_timeout_s` (pass it as `uvicorn.run(..., http=...)`)."""

    class HeaderTimeoutProtocol(AutoHTTPProtocol):  # type: ignore[misc, valid-type]
        _head_timer: asyncio.TimerHandle | None = None
        _cycle_seen: Any = None

        def _arm_head_timer(self) -> None:
            self._cancel_head_timer()
            self._head_timer = self.loop.call_later(header_timeout_s, self._head_timed_out)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if not self.transport.is_closing():
                self.transport.close()

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm_head_timer()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.cycle is not None and self.cycle is not self._cycle_seen:  # a request's head was complete
                self._cycle_seen = self.cycle
                self._cancel_head_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            # The next head's clock starts now, unless the client pipelined it already (then the
            # latest cycle is that request's, still unanswered).
            if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
                self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

    HeaderTimeoutProtocol.__name__ = HeaderTimeoutProtocol.__qualname__ = f"HeaderTimeout{AutoHTTPProtocol.__name__}"
    return HeaderTimeoutProtocol
