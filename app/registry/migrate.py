"""Alembic from code: `upgrade`, `downgrade`, and `prestart` (migrations + bootstrap key).

The migration scripts live in migrations/ at the repository top (alembic.ini beside them points
there too); `alembic_config` finds them relative to this package, so `refit db upgrade`, the
server's start and the tests all run the same scripts without a working-directory convention.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config

from app.settings import Settings

REPO_ROOT = Path(__file__).resolve().parents[2]
MIGRATIONS_DIR = REPO_ROOT / "migrations"


def alembic_config(url: str) -> Config:
    cfg = Config(str(REPO_ROOT / "alembic.ini")) if (REPO_ROOT / "alembic.ini").exists() else Config()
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
