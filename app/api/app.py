"""The FastAPI application factory: `create_app(settings=None, dispatcher=None)`."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from starlette.concurrency import run_in_threadpool

from app.api.dispatch import JobDispatcher, NoopDispatcher
from app.api.errors import PROBLEM_JSON, install_error_handlers
from app.api.headers import SecurityHeaders
from app.api.deps import authenticate
from app.api.key_cache import KeyCache
from app.api.limits import RequestGate, flat_routes
from app.api.metrics import Metrics, MetricsMiddleware
from app.api.routers import controllers, health, jobs, keys, objects, reconfigurations, workers
from app.api.schemas import ControllerCreate
from app.control.geometry import AssemblyObject
from app.registry.db import database_for
from app.registry.store import LocalArtefactStore
from app.settings import Settings, get_settings
from app.web import mount_web

log = logging.getLogger("refit.api")

DESCRIPTION = """The Refit registry: assembly objects, source and reconfigured controllers, trained agents
and reconfiguration jobs. Authenticate with `X-API-Key` (scopes read < write < admin). Every error
is RFC 9457 problem details (`application/problem+json`): `{"type", "title", "status", "detail",
"errors": [{"field", "reason"}]}`. Lists are paginated with `limit` and the
opaque `cursor` from `next_cursor`. POSTs that create accept an `Idempotency-Key` header."""


def create_app(settings: Settings | None = None, dispatcher: JobDispatcher | None = None) -> FastAPI:
    """Build the API. `dispatcher` receives each new job's id (default: none, jobs stay queued)."""
    settings = settings or get_settings()
    db = database_for(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.migrate_on_start:
            from app.registry.migrate import prestart

            await run_in_threadpool(prestart, settings)
        app.state.store = LocalArtefactStore(settings.store_dir)
        from app.cad.isolation import CadLimits, cad_pool

        if settings.cad_prestart:
            cad_pool(CadLimits.from_settings(settings)).start()  # warm CAD workers before the first upload
        yield
        db.dispose()

    # /docs is the dashboard's own page (app/web: Swagger UI served locally, no CDN); no ReDoc (it loads from a CDN)
    app = FastAPI(title="Refit registry", version="1", description=DESCRIPTION, lifespan=lifespan, docs_url=None,
                  redoc_url=None)
    app.state.settings = settings
    app.state.db = db
    app.state.store = LocalArtefactStore(settings.store_dir)
    app.state.dispatcher = dispatcher or NoopDispatcher()
    app.state.metrics = Metrics(db)

    def lookup_key(key: str):  # noqa: ANN202 - a Principal, or KeyRefused
        with db.session() as s:
            return authenticate(s, key)

    authenticate_key = app.state.authenticate = KeyCache(lookup_key, settings.key_cache_s)

    install_error_handlers(app)
    for module in (objects, controllers, reconfigurations, jobs, keys, workers, health):
        app.include_router(module.router)
    mount_web(app)  # the dashboard (step 7): pages at /, assets at /static

    # Outermost first: metrics see every answer, including the gate's 401s and 413s.
    app.add_middleware(RequestGate, authenticate=authenticate_key, json_limit=settings.max_json_body_bytes,
                       upload_limit=settings.max_upload_bytes, routes=flat_routes(app.routes),
                       body_timeout_s=settings.body_timeout_s)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"], allow_headers=["*"])
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    app.add_middleware(SecurityHeaders)  # added last, so outermost: on every answer, the gate's included

    def openapi() -> dict:
        # The controller route parses its body by hand (JSON or multipart); add its JSON schema here.
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            # (and so does the object route since step 11: JSON or a CAD file)
            for model, ref in ((ControllerCreate, "ControllerCreate"), (AssemblyObject, "AssemblyObject-Input")):
                extra = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, sub in extra.pop("$defs", {}).items():
                    comps.setdefault(name, sub)
                comps.setdefault(ref, extra)
            _problem_json_only(schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def _problem_json_only(schema: dict) -> None:
    """Error answers are application/problem+json (RFC 9457): drop the application/json entry FastAPI adds."""
    for ops in schema.get("paths", {}).values():
        for op in ops.values():
            for code, resp in op.get("responses", {}).items():
                content = resp.get("content", {})
                if code[:1] in "45" and PROBLEM_JSON in content:
                    content.pop("application/json", None)
