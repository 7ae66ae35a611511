"""``gnmap serve``: the service's Prefect deployments, served from this process.

- ``gnmap-rebuild/nightly``: the full rebuild on a cron schedule (default 02:00 local time), of
  every region (one release each) or of the configured one.
- ``gnmap-refuse/on-ingest``: the incremental re-fusion, triggered by the
  :data:`flows.service.TOURS_INGESTED_EVENT` event that ``gnmap ingest`` emits once per region
  whose tiles changed; the run re-fuses that region only (its ``region`` parameter is templated
  from the event's payload). At most one runs at a time; further triggers queue behind it (each
  finds its region's tiles still dirty, or nothing to do).
- ``gnmap-train/on-demand``: model training, run from the UI or ``prefect deployment run``.

Runs, task runs, logs and artifacts show in the Prefect UI of the server at ``PREFECT_API_URL``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tzlocal

from flows.service import TOURS_INGESTED_EVENT, rebuild_flow, update_flow
from flows.train import train_flow

DEFAULT_CRON = "0 2 * * *"
REBUILD_DEPLOYMENT = "gnmap-rebuild/nightly"
UPDATE_DEPLOYMENT = "gnmap-refuse/on-ingest"
TRAIN_DEPLOYMENT = "gnmap-train/on-demand"


def local_timezone_name() -> str:
    """The machine's IANA time zone (``TZ``, else the system setting, found by ``tzlocal``), else UTC.

    The nightly cron is meant in the operators' local time, so the schedule carries their zone.
    """
    return tzlocal.get_localzone_name() or "UTC"


@dataclass(frozen=True, slots=True)
class ServeConfig:
    """What ``gnmap serve`` registers.

    Attributes:
        db_url: the map database every run uses.
        method: fusion method name (``gnmap``, ``gmm``, ``vote``).
        cron: the nightly rebuild's cron expression, in ``timezone``.
        timezone: IANA time zone of the cron schedule (default: this machine's).
        dask_address: run tile tasks on this Dask scheduler (``tcp://HOST:PORT``), if set.
        workers: or on this many local Dask workers, if set.
        train_out: where the on-demand training writes its model and card.
        region: serve this region only (its nightly rebuild and its ingest events); default all.
    """

    db_url: str
    method: str
    cron: str = DEFAULT_CRON
    timezone: str = "UTC"
    dask_address: str | None = None
    workers: int | None = None
    train_out: str = "data/models"
    region: str | None = None


def build_deployments(config: ServeConfig) -> list[Any]:
    """The three runner deployments (not yet registered)."""
    from prefect.client.schemas.objects import ConcurrencyLimitConfig
    from prefect.events import DeploymentEventTrigger
    from prefect.schedules import Cron

    tiles = {"dask_address": config.dask_address, "workers": config.workers}
    release = {"db_url": config.db_url, "method": config.method, **tiles, "region": config.region}
    scope = f"region {config.region}" if config.region else "every region"
    rebuild = rebuild_flow.to_deployment(
        name="nightly",
        schedule=Cron(config.cron, timezone=config.timezone),
        parameters=release,
        description=f"Full rebuild of {scope} (a release each), cron '{config.cron}' ({config.timezone}).",
        tags=["gnmap", "nightly"],
    )
    refuse = update_flow.to_deployment(
        name="on-ingest",
        parameters=release,
        triggers=[
            DeploymentEventTrigger(
                name="gnmap: tours ingested -> refuse",
                expect={TOURS_INGESTED_EVENT},
                match={"prefect.resource.id": f"gnmap.region.{config.region or '*'}"},
                # rendered by the server from the triggering event: only that region is re-fused
                parameters={"region": "{{ event.payload.region }}"},
            )
        ],
        concurrency_limit=ConcurrencyLimitConfig(limit=1),
        description="Incremental re-fusion of the tiles that new tours touched, in the region of the event.",
        tags=["gnmap", "incremental"],
    )
    train = train_flow.to_deployment(
        name="on-demand",
        parameters={
            "preset_name": "default",
            "out_dir": config.train_out,
            "work_dir": str(Path(config.train_out) / "work"),
        },
        description="Train, export and card a fusion model (run on demand).",
        tags=["gnmap", "training"],
    )
    return [rebuild, refuse, train]


def serve_forever(config: ServeConfig) -> None:
    """Register the deployments and execute their runs until interrupted (Ctrl-C / SIGTERM)."""
    from prefect import serve

    serve(*build_deployments(config), print_starting_message=True)
