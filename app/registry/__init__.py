"""Persistence: SQLAlchemy models, sessions, queries and the content-addressed artefact store."""
