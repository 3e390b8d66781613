"""Security headers on every answer (pure ASGI middleware, so that event streams are not buffered).

Each response gets `X-Content-Type-Options: nosniff` (a browser never runs a JSON or SVG answer as
something else), `Referrer-Policy: no-referrer` (URLs with ids do not leak to other sites) and a
Content-Security-Policy. A response that sets its own CSP keeps it (the dashboard's page, the API
docs page); every other one gets `API_CSP`, which lets a document load nothing and be framed
nowhere: an API answer or an asset opened on its own runs no script, and no page embeds ours.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: For answers that are not pages: nothing may load, no frame may hold them. SVG drawings style
#: themselves with attributes, hence inline styles.
API_CSP = "default-src 'none'; style-src 'unsafe-inline'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
SECURITY_HEADERS: dict[bytes, bytes] = {
    b"content-security-policy": API_CSP.encode(),
    b"x-content-type-options": b"nosniff",
    b"referrer-policy": b"no-referrer",
}


class SecurityHeaders:
    """Adds `SECURITY_HEADERS` to every HTTP response that does not set them itself."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                headers += [(name, value) for name, value in SECURITY_HEADERS.items() if name not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)
