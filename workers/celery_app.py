"""The Celery app, configured from `app.settings.Settings`.

Production: REFIT_BROKER_URL=redis://... . Embedded default (REFIT_BROKER_URL empty): kombu's
filesystem transport under `<data_dir>/broker`, with atomic message files (workers/broker.py), a
real broker that needs no server and works across the processes of one machine (the API and its
worker).

Reliability settings (issue 6): JSON only; late acknowledgement and reject-on-worker-lost, so a
message whose worker died is delivered again; prefetch of one, so a long stage does not hold
other jobs' messages; a visibility timeout longer than the longest stage; no result backend
(the database is the source of truth: a message carries only a job id).
"""

from __future__ import annotations

from pathlib import Path

from celery import Celery

from app.settings import Settings, get_settings

#: Longest stage we plan for (a full WDPD transfer at large budgets), with margin.
VISIBILITY_TIMEOUT_S = 6 * 3600


#: The embedded broker's transport class.
EMBEDDED_TRANSPORT = "workers.broker:Transport"


def broker_config(settings: Settings) -> tuple[str, dict]:
    """The broker URL and transport options for these settings."""
    if settings.broker_url:
        return settings.broker_url, {"visibility_timeout": VISIBILITY_TIMEOUT_S}
    return "filesystem://", embedded_broker_options(Path(settings.data_dir).resolve() / "broker")


def embedded_broker_options(folder: Path) -> dict:
    """Transport options of the embedded broker under `folder` (created): messages in `queue/`."""
    for sub in ("queue", "processed", "control"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    return {
        "data_folder_in": str(folder / "queue"),
        "data_folder_out": str(folder / "queue"),
        "processed_folder": str(folder / "processed"),
        "control_folder": str(folder / "control"),  # exchange bindings; the default is ./control
        "store_processed": False,
    }


def make_celery(settings: Settings | None = None) -> Celery:
    settings = settings or get_settings()
    url, options = broker_config(settings)
    app = Celery("refit", broker=url, include=["workers.tasks"])
    app.conf.update(
        broker_transport=None if settings.broker_url else EMBEDDED_TRANSPORT,
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        task_ignore_result=True,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        broker_transport_options=options,
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,  # a restarted Redis is waited for, not given up on
        task_default_queue="refit",
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        worker_cancel_long_running_tasks_on_connection_loss=False,
    )
    return app


celery_app = make_celery()
