"""What pyproject.toml cannot say: the packages (with the migrations mapped in) and the seed's build hook.

The Alembic scripts live in the checkout's top-level migrations/ and ship as the package
app.registry.migrations: package_dir maps the folder, and because a mapped folder is outside what
package discovery sees, the package list is built here. Wheels and editable installs alike then
import it from there (their package data is declared in pyproject.toml).

The seed registry (models_store/seed) travels inside the wheel as app/registry/seed_data. It stays at
models_store/seed in the checkout (where `refit seed build` writes it and the editable install reads
it); a regular build copies it into the package, so an installed wheel can run `refit seed load` with
no checkout and no download.
"""

import shutil
from pathlib import Path

from setuptools import find_namespace_packages, setup
from setuptools.command.build_py import build_py

SEED = Path(__file__).resolve().parent / "models_store" / "seed"
MIGRATIONS = "app.registry.migrations"


class BuildWithSeed(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):  # the editable install reads models_store/seed in place
            return
        if not (SEED / "manifest.json").is_file():
            raise SystemExit(f"the seed registry is missing: {SEED}/manifest.json")
        target = Path(self.build_lib) / "app" / "registry" / "seed_data"
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(SEED, target, ignore=shutil.ignore_patterns("*.png"))


setup(
    packages=sorted({*find_namespace_packages(include=["app*", "workers*"]), MIGRATIONS, f"{MIGRATIONS}.versions"}),
    package_dir={MIGRATIONS: "migrations"},
    cmdclass={"build_py": BuildWithSeed},
)
