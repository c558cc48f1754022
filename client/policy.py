"""What the sync and async clients share: the server's URL, the API key, the timeout of an
attempt, and the request loop's decisions after a failed attempt (wait and retry, as
client.retry's rules say, or give up), each retry logged on the `yolo3d.client` logger."""
from __future__ import annotations

import logging

import httpx

from yolo3d.client.errors import Yolo3DConnectionError
from yolo3d.client.payload import _Request
from yolo3d.client.responses import _error_detail
from yolo3d.client.retry import RETRY_STATUSES, retry_after_seconds, retry_delay

log = logging.getLogger("yolo3d.client")
# A library's records are the application's to show: without a handler of the application's,
# Python would print the retry warnings to stderr (and into the one-line errors of the CLI).
log.addHandler(logging.NullHandler())


def _base_url(url: str) -> str:
    """The server's URL as given -> its base (no trailing slash); ValueError if not http(s)."""
    url = url.strip()
    if not url.startswith(("http://", "https://")):
        raise ValueError(f"url must start with http:// or https://, got {url!r}")
    return url.rstrip("/")


def _check_settings(timeout: float, retries: int, backoff: float, concurrency: int | None = None
                    ) -> None:
    """ValueError for a setting out of range; one sentence naming it, before anything is sent."""
    if timeout <= 0:
        raise ValueError(f"timeout must be > 0 seconds, got {timeout}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    if backoff < 0:
        raise ValueError(f"backoff must be >= 0 seconds, got {backoff}")
    if concurrency is not None and concurrency < 1:
        raise ValueError(f"concurrency must be >= 1, got {concurrency}")


class _ConnectionPolicy:
    """What the sync and async clients share: the server's URL, the API key's header, the
    timeout of an attempt and the retry policy, with the decisions of the request loop (wait
    and retry, or give up). Each client adds its own HTTP pool and loop (blocking or awaited).
    """

    def __init__(self, url: str, timeout: float, retries: int, api_key: str | None,
                 backoff: float, max_retry_delay: float):
        _check_settings(timeout, retries, backoff)
        if max_retry_delay < 0:
            raise ValueError(f"max_retry_delay must be >= 0 seconds, got {max_retry_delay}")
        self.url = _base_url(url)
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.backoff = float(backoff)
        self.max_retry_delay = float(max_retry_delay)
        self._headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}

    def __repr__(self) -> str:  # the API key stays out of logs and tracebacks
        return f"{type(self).__name__}({self.url!r}, retries={self.retries})"

    def _transport_failed(self, req: _Request, attempt: int, e: httpx.TransportError
                          ) -> float:
        """-> seconds to wait before the next attempt, or raise Yolo3DConnectionError."""
        what = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        if attempt >= self.retries:
            tries = f" after {attempt + 1} attempts" if attempt else ""
            raise Yolo3DConnectionError(f"cannot reach the yolo3d server at {self.url} "
                                        f"({what}){tries}") from None
        wait = retry_delay(attempt, self.backoff, None, self.max_retry_delay)
        log.warning("%s %s: %s; retry %d of %d in %.2f s", req.method, req.path, what,
                    attempt + 1, self.retries, wait)
        return wait

    def _status_retry(self, req: _Request, attempt: int, resp: httpx.Response) -> float | None:
        """-> seconds to wait before retrying this answer, or None to keep it (success, a 4xx,
        or the retries spent: the caller then raises it)."""
        if resp.status_code not in RETRY_STATUSES or attempt >= self.retries:
            return None
        after = retry_after_seconds(resp.headers.get("retry-after"))
        wait = retry_delay(attempt, self.backoff, after, self.max_retry_delay)
        log.warning("%s %s: HTTP %d (%s); retry %d of %d in %.2f s", req.method, req.path,
                    resp.status_code, _error_detail(resp), attempt + 1, self.retries, wait)
        return wait
