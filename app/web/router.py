"""Routes of the dashboard: the single page, its static files, the charting library, section SVGs,
and the API docs page (/docs, Swagger UI).

The page itself is a static HTML shell with a small ES-module app (app/web/static/js); every figure
it shows comes from the REST API. Section drawings are rendered here, server-side, by
`app.control.drawing.section_svg`, so the browser draws exactly what `refit geometry show --svg`
draws. Plotly's bundle is served from the installed `plotly` Python package (no CDN, no copy in
the tree), so the dashboard works on a machine without Internet access.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from importlib.util import find_spec
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Body, FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

from app.api.deps import PathId, ReadKey, SessionDep
from app.api.errors import ApiError
from app.api.routers import responses
from app.control.drawing import section_svg
from app.control.geometry import AssemblyObject, parse_assembly_object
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


@lru_cache(maxsize=4)
def _etag(path: Path, mtime_ns: int) -> str:
    return '"' + hashlib.sha256(path.read_bytes()).hexdigest()[:32] + '"'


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
    headers = {"ETag": etag, "Cache-Control": "public, max-age=86400"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return FileResponse(path, media_type="text/javascript", headers=headers)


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
def stored_section_svg(object_id: PathId, session: SessionDep, _: ReadKey, size_px: int = 200) -> Response:
    """The stored object's cross-section with its centroid and the R_hat circle."""
    row = session.get(AssemblyObjectRow, object_id)
    if row is None:
        raise ApiError(404, f"no object with id {object_id}")
    size = max(64, min(size_px, 800))
    return Response(section_svg(parse_assembly_object(row.geometry).section, size_px=size, title=row.name), media_type=SVG)


@router.post("/ui/section-preview.svg", response_class=Response, responses=responses())
def preview_section_svg(spec: Annotated[AssemblyObject, Body()], _: ReadKey) -> Response:
    """Draw a geometry that is not stored (the form's preview); bad geometry gets the API's 422 body."""
    return Response(section_svg(parse_assembly_object(spec).section, size_px=200, title=spec.name), media_type=SVG)


def mount_web(app: FastAPI) -> None:
    """Add the dashboard to the API app: pages at `/`, assets at `/static`."""
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
