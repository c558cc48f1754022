"""Connections that never send a whole request are closed: uvicorn's h11 protocol with a
deadline for a request's head.

uvicorn times a connection out only between requests (`timeout_keep_alive`, after a response)
and never while it waits for a request's headers: a client that connects and says nothing, or
trickles header lines, held its socket for as long as it liked (docs/RELIABILITY.md measured
30-40 s and more with uvicorn 0.56). Here every connection must deliver a complete request
head within `header_timeout_s` of opening, or of the end of its previous response; else it is
closed. A request whose head has arrived is not timed by this (its body has the service's own
deadline, Settings.body_timeout_s, and the inference its admission gate).

`yolo3d serve` hands uvicorn this class (`http=`); the deadline comes from the environment
(YOLO3D_HEADER_TIMEOUT_S, which serve sets from the settings before the workers start), because
uvicorn builds one protocol object per connection from the class alone, in every worker.
"""
from __future__ import annotations

import asyncio
import os

from uvicorn.protocols.http.h11_impl import H11Protocol

HEADER_TIMEOUT_ENV = "YOLO3D_HEADER_TIMEOUT_S"
DEFAULT_HEADER_TIMEOUT_S = 10.0
# How uvicorn names this class in a worker (Config(http=...) takes an import string).
IMPORT_PATH = "yolo3d.server.connections:HeadDeadlineProtocol"


def header_timeout() -> float:
    """The deadline for a request's head, seconds: YOLO3D_HEADER_TIMEOUT_S, else 10."""
    return float(os.environ.get(HEADER_TIMEOUT_ENV, DEFAULT_HEADER_TIMEOUT_S))


class HeadDeadlineProtocol(H11Protocol):
    """H11Protocol whose connections close when no complete request head arrives in time."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._head_timeout = header_timeout()
        self._head_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def handle_events(self) -> None:
        before = self.cycle
        super().handle_events()
        if self.cycle is not before:  # a request's head was parsed: it is no longer waited for
            self._disarm()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            # The next request's head has the same time (a trickle after a response would
            # otherwise cancel the keep-alive timer with its first byte and never end).
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._disarm()
        self._head_deadline = self.loop.call_later(self._head_timeout, self._too_slow)

    def _disarm(self) -> None:
        if self._head_deadline is not None:
            self._head_deadline.cancel()
            self._head_deadline = None

    def _too_slow(self) -> None:
        self._head_deadline = None
        in_request = self.cycle is not None and not self.cycle.response_complete
        if not in_request and not self.transport.is_closing():
            self.transport.close()
