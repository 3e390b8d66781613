"""Alembic from code: `upgrade`, `downgrade`, and `prestart` (migrations + bootstrap key).

The migration scripts and `alembic.ini` live in the checkout's top-level `migrations/`, which the build
maps into the package as `app.registry.migrations` (setup.py). They are found with importlib.resources,
so an installed wheel migrates exactly as the checkout does, and `refit db upgrade`, the server's start
and the tests run the same scripts from any working folder.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from alembic import command
from alembic.config import Config

from app.settings import Settings



#: Alembic's script folder: the checkout's migrations/ (editable install) or the wheel's copy; both are the
#: package app.registry.migrations, installed unzipped, so the folder is a real path.
MIGRATIONS_DIR = Path(str(resources.files("app.registry.migrations")))
ALEMBIC_INI = MIGRATIONS_DIR / "alembic.ini"


def alembic_config(url: str) -> Config:
    cfg = Config(str(ALEMBIC_INI))
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    cfg.attributes["configure_logging"] = False
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str = "base") -> None:
    command.downgrade(alembic_config(url), revision)


def prestart(settings: Settings) -> None:
    """What runs before the API serves: `upgrade head`, the store's folders, the bootstrap key."""
    from app.registry.db import Database
    from app.registry.keys import ensure_bootstrap_key
    from app.registry.store import LocalArtefactStore

    upgrade(settings.sqlalchemy_url)
    LocalArtefactStore(settings.store_dir)
    if settings.bootstrap_api_key is not None:
        db = Database(settings.sqlalchemy_url)
        try:
            with db.session() as s:
                ensure_bootstrap_key(s, settings.bootstrap_api_key.get_secret_value())
        finally:
            db.dispose()
