"""Celery transport for the pipeline: the app (`celery_app`) and thin tasks (`tasks`)."""
