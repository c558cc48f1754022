"""The errors the SDK raises: `Yolo3DError` and its two kinds, an error answer of the server
(`Yolo3DHTTPError`) and no answer at all (`Yolo3DConnectionError`).

They need neither httpx nor pydantic, so `yolo3d detect` can name them on a base install."""
from __future__ import annotations


class Yolo3DError(Exception):
    """Base of every error this SDK raises (besides ValueError/FileNotFoundError for bad input).

    `item` is the position in `detect_many`'s items of the request that failed (None for a
    single call), so a caller of a batch can say which input it was."""

    item: int | None = None


class Yolo3DHTTPError(Yolo3DError):
    """The server answered with an error status. `detail` is the server's own sentence.

    `status` is the HTTP status; `is_client_error` (4xx: fix the request, retrying will not
    help) tells it apart from a server-side failure (5xx). `retry_after` holds the server's
    Retry-After in seconds when it sent one (a 503 after the retries ran out)."""

    def __init__(self, status: int, detail: str, retry_after: float | None = None):
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail
        self.retry_after = retry_after

    @property
    def is_client_error(self) -> bool:
        return 400 <= self.status < 500


class Yolo3DConnectionError(Yolo3DError):
    """The server could not be reached (refused, reset, timed out) after every retry."""
