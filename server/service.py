"""What one app holds, and the dependencies through which its routes reach it.

One `Service` per app, on `app.state.service` (create_app puts it there; nothing is held at
module level): the settings, the metrics, the admission gate and the pipeline once it is loaded.
Routes take it with `Depends(get_service)`; `require_key` and `ready_pipeline` are the checks
that come before a route's own work.
"""
from __future__ import annotations

import asyncio
import hmac
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request

from yolo3d.server.metrics import Metrics
from yolo3d.server.pipeline import Pipeline
from yolo3d.server.settings import Settings


class ClientError(Exception):
    """A refusal: `status` and `detail` go to the client, `reason` labels yolo3d_rejected_total
    (the status code unless said otherwise)."""

    def __init__(self, status: int, detail: str, headers: dict | None = None,
                 reason: str | None = None):
        self.status, self.detail, self.headers = status, detail, headers
        self.reason = reason or str(status)


class Gate:
    """At most `concurrent` inferences at once and `queue` waiting; the rest are refused."""

    def __init__(self, concurrent: int, queue: int):
        self._sem = asyncio.Semaphore(concurrent)
        self.capacity = concurrent + queue
        self.inside = 0

    def enter(self) -> bool:
        if self.inside >= self.capacity:
            return False
        self.inside += 1
        return True

    def leave(self) -> None:
        self.inside -= 1

    async def run(self, fn, *args):
        async with self._sem:
            return await asyncio.to_thread(fn, *args)


@dataclass
class Service:
    """One app's state; `ready` once the pipeline is loaded and warmed up, until shutdown."""

    settings: Settings
    metrics: Metrics = field(default_factory=Metrics)
    pipeline: Pipeline | None = None
    ready: bool = False
    gate: Gate | None = None  # made by the lifespan, on the loop that serves


def get_service(request: Request) -> Service:
    """The Service of the app that received the request."""
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


def require_key(request: Request, service: ServiceDep) -> None:
    """401 unless the request carries the API key (when one is set), compared in constant time."""
    settings = service.settings
    key = settings.api_key.get_secret_value() if settings.api_key else None
    if not key:
        return
    got = request.headers.get("authorization", "")
    if not hmac.compare_digest(got.encode(), f"Bearer {key}".encode()):
        raise ClientError(401, "missing or wrong API key: send 'Authorization: Bearer KEY'",
                          {"WWW-Authenticate": "Bearer"})


def admit(service: Service) -> None:
    """A place in the admission gate for one inference (the caller leaves it with
    service.gate.leave()); 503 with Retry-After at once when every place is taken."""
    gate = service.gate
    if not gate.enter():
        raise ClientError(503, f"server busy: {gate.capacity} requests are already "
                               "running or queued; retry shortly",
                          {"Retry-After": str(service.settings.retry_after_s)},
                          reason="overloaded")


def ready_pipeline(service: ServiceDep) -> Pipeline:
    """The loaded pipeline; 503 with Retry-After before the model is loaded and warmed up."""
    if not service.ready or service.pipeline is None:
        raise ClientError(503, "the model is not loaded yet",
                          {"Retry-After": str(service.settings.retry_after_s)})
    return service.pipeline
