"""Alembic's scripts for the registry: env.py, script.py.mako, versions/ and alembic.ini.

The folder is the package `app.registry.migrations` (setup.py maps it there), so that the wheel ships it
and importlib.resources finds it the same way in an editable checkout and in an installed wheel.
"""
