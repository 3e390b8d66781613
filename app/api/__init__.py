"""The REST API (HTTP only): `create_app` builds it; routers per resource live in app/api/routers."""

from app.api.app import create_app

__all__ = ["create_app"]
