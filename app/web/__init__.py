"""The dashboard (step 7): pages at `/`, static assets at `/static`, section drawings under `/ui`.

`mount_web(app)` is the one call `app.api.app.create_app` makes; the pages talk to the REST API
under `/api/v1` with the user's key, so the dashboard has no privileges of its own.
"""

from app.web.router import mount_web

__all__ = ["mount_web"]
