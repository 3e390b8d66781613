"""Routes of the dashboard: the single page, its static files, the charting library, section SVGs,
and the API docs page (/docs, Swagger UI).

The page itself is a static HTML shell with a small ES-module app (app/web/static/js); every figure
it shows comes from the REST API. Section drawings are rendered here, server-side, by
`app.control.drawing.section_svg`, so the browser draws exactly what `refit geometry show --svg`
draws. Plotly's bundle is served from the installed `plotly` Python package (no CDN, no copy in
the tree), so the dashboard works on a machine without Internet access.

Static files and Plotly go out gzip-compressed when the browser accepts it (compressed once per file
version and kept in memory: plotly.min.js is 4.8 MB, 1.4 MB compressed), with an ETag and
Cache-Control. Only these answers are compressed: a GZipMiddleware would also buffer the job's
server-sent events.
"""

from __future__ import annotations

import gzip
import hashlib
import threading
from functools import lru_cache
from importlib.util import find_spec
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.types import Scope

from app.api.deps import PathId, ReadKey, SessionDep
from app.api.errors import ApiError
from app.api.heavy import run_heavy, stored_drawing
from app.api.routers import responses
from app.api.routers.objects import assembly_spec_from_json
from app.control.drawing import section_svg
from app.control.geometry import parse_assembly_object
from app.registry.models import AssemblyObjectRow

STATIC_DIR = Path(__file__).parent / "static"
#: What the page may load: only this origin (offline by construction). Plotly injects <style>
#: elements and inline style attributes, hence 'unsafe-inline' for styles only.
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
    "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
#: The API docs page: Swagger UI's script and styles from this origin only (app/web/static/js/docs.js
#: starts it; no inline script), "Try it out" calls this origin only.
DOCS_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
#: The files of the `swagger-ui-bundle-v2` package that /docs uses, with their media types.
SWAGGER_ASSETS = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css", "favicon-32x32.png": "image/png"}
DOCS_HTML = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>Refit registry - API docs</title>
<link rel="icon" type="image/png" href="/docs/assets/favicon-32x32.png">
<link rel="stylesheet" href="/docs/assets/swagger-ui.css">
</head>
<body>
<div id="swagger-ui"></div>
<script src="/docs/assets/swagger-ui-bundle.js"></script>
<script src="/static/js/docs.js"></script>
</body>
</html>
"""
SVG = "image/svg+xml"

router = APIRouter(tags=["dashboard"], include_in_schema=False)


def plotly_bundle() -> Path:
    """plotly.min.js as shipped in the `plotly` package's package_data."""
    spec = find_spec("plotly")
    if spec is None or spec.origin is None:
        raise ApiError(500, "the plotly package is not installed; the dashboard's charts need it (pip install plotly)")
    path = Path(spec.origin).parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise ApiError(500, f"plotly.min.js not found at {path}")
    return path


#: how long a browser may use a dashboard file without asking again; after that it revalidates (ETag)
STATIC_MAX_AGE_S = 300
PLOTLY_MAX_AGE_S = 86400


@lru_cache(maxsize=4)
def _etag(path: Path, mtime_ns: int) -> str:
    return '"' + hashlib.sha256(path.read_bytes()).hexdigest()[:32] + '"'


@lru_cache(maxsize=64)
def _gzipped(path: Path, mtime_ns: int) -> bytes:
    """The file compressed (level 6: plotly.min.js in about 0.2 s, once per version of the file)."""
    return gzip.compress(path.read_bytes(), compresslevel=6, mtime=0)


def _accepts_gzip(headers: Headers) -> bool:
    return any(part.split(";")[0].strip() in ("gzip", "*") for part in headers.get("accept-encoding", "").split(","))


def compressed_file(path: Path, media_type: str, headers: dict[str, str], request_headers: Headers) -> Response:
    """`path` with `headers`, gzip-compressed when the client accepts it (Vary says the answer depends on it)."""
    headers = {**headers, "Vary": "Accept-Encoding"}
    if _accepts_gzip(request_headers):
        body = _gzipped(path, path.stat().st_mtime_ns)
        return Response(body, media_type=media_type, headers={**headers, "Content-Encoding": "gzip"})
    return FileResponse(path, media_type=media_type, headers=headers)


class CompressedStaticFiles(StaticFiles):
    """StaticFiles whose 200s are gzip-compressed (when accepted) and carry Cache-Control."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        cache = {"Cache-Control": f"public, max-age={STATIC_MAX_AGE_S}"}
        if response.status_code == 304:
            response.headers.update(cache)
        if not isinstance(response, FileResponse) or response.status_code != 200:
            return response
        keep = {k: response.headers[k] for k in ("etag", "last-modified") if k in response.headers}
        media = response.media_type or "application/octet-stream"
        return compressed_file(Path(response.path), media, {**keep, **cache}, Headers(scope=scope))


def _page() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers={"Content-Security-Policy": CSP, "Cache-Control": "no-cache"})


@router.get("/")
def index() -> FileResponse:
    """The dashboard shell; the client routes by URL fragment (#/objects, #/jobs/3, ...)."""
    return _page()


@router.get("/favicon.ico")
def favicon() -> FileResponse:
    return FileResponse(STATIC_DIR / "favicon.svg", media_type=SVG)


@router.get("/vendor/plotly.min.js")
def plotly_js(request: Request) -> Response:
    path = plotly_bundle()
    etag = _etag(path, path.stat().st_mtime_ns)
    headers = {"ETag": etag, "Cache-Control": f"public, max-age={PLOTLY_MAX_AGE_S}"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return compressed_file(path, "text/javascript", headers, request.headers)


@router.get("/docs")
def api_docs() -> HTMLResponse:
    """Swagger UI on the live OpenAPI document, every file from this origin."""
    return HTMLResponse(DOCS_HTML, headers={"Content-Security-Policy": DOCS_CSP, "Cache-Control": "no-cache"})


@router.get("/docs/assets/{name}")
def swagger_asset(name: str) -> FileResponse:
    """One of `SWAGGER_ASSETS`, from the installed swagger-ui-bundle-v2 package."""
    if name not in SWAGGER_ASSETS:
        raise ApiError(404, f"no docs asset named {name}")
    try:
        from swagger_ui_bundle import swagger_ui_path
    except ImportError:
        raise ApiError(500, "the swagger-ui-bundle-v2 package is not installed; /docs needs it") from None
    return FileResponse(Path(str(swagger_ui_path)) / name, media_type=SWAGGER_ASSETS[name],
                        headers={"Cache-Control": "public, max-age=86400"})


@router.get("/ui/objects/{object_id}/section.svg", response_class=Response, responses=responses(404))
async def stored_section_svg(object_id: PathId, session: SessionDep, _: ReadKey, size_px: int = 200) -> Response:
    """The stored object's cross-section with its centroid and the R_hat circle.

    Drawn once per object and size, on the heavy-work pool, then served from memory (app/api/heavy.py):
    a burst of reads of heavy objects neither re-resolves them nor takes the threads /health needs."""
    row = await run_in_threadpool(session.get, AssemblyObjectRow, object_id)
    if row is None:
        raise ApiError(404, f"no object with id {object_id}")
    size = max(64, min(size_px, 800))
    return Response(await stored_drawing(row, size), media_type=SVG)


def _draw_spec(raw: bytes) -> str:
    spec = assembly_spec_from_json(raw)
    return section_svg(parse_assembly_object(spec).section, size_px=200, title=spec.name)


@router.post("/ui/section-preview.svg", response_class=Response, responses=responses())
async def preview_section_svg(request: Request, _: ReadKey) -> Response:
    """Draw a geometry that is not stored (the form's preview); bad geometry gets the API's 422 body.

    The body is parsed, validated, resolved and drawn on the heavy-work pool, never on the event loop."""
    return Response(await run_heavy(_draw_spec, await request.body()), media_type=SVG)


def mount_web(app: FastAPI) -> None:
    """Add the dashboard to the API app: pages at `/`, assets at `/static`."""
    app.include_router(router)
    app.mount("/static", CompressedStaticFiles(directory=STATIC_DIR), name="static")
    threading.Thread(target=_warm_plotly, name="gzip-plotly", daemon=True).start()


def _warm_plotly() -> None:
    """Compress plotly.min.js in the background at start-up, so that the first page load does not wait for it."""
    try:
        path = plotly_bundle()
        _etag(path, path.stat().st_mtime_ns)
        _gzipped(path, path.stat().st_mtime_ns)
    except ApiError:
        pass  # no plotly: its route says so when asked
