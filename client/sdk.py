"""The Python SDK of the yolo3d service: `Yolo3DClient` (blocking) and `AsyncYolo3DClient`.

    with Yolo3DClient("http://localhost:8000") as client:
        result = client.detect("000001.bin", score_threshold=0.4)   # -> DetectResponse
        for d in result.detections:
            print(d.cls, d.score, d.x, d.y, d.z, d.yaw)

Both clients parse answers into their own models (`client.models`, checked against the
server's OpenAPI schema by tests/client/test_models.py) and import nothing else of the project:
no torch, no onnxruntime, no FastAPI. A request that fails for
a passing reason (the server unreachable, a timeout, 502/503/504) is retried with exponential
backoff, honouring the server's Retry-After; a 4xx is the caller's mistake and raised at once.
"""
from __future__ import annotations

import asyncio
import email.utils
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from pydantic import ValidationError

from yolo3d.client.models import API_VERSION, DetectResponse

log = logging.getLogger("yolo3d.client")
# A library's records are the application's to show: without a handler of the application's,
# Python would print the retry warnings to stderr (and into the one-line errors of the CLI).
log.addHandler(logging.NullHandler())

# What `detect` takes as a point cloud: a .bin path, the raw .bin bytes, or an (N, D) array.
PointsInput = str | os.PathLike | bytes | bytearray | memoryview | np.ndarray
# A KITTI calib: a file path, or the file's text (a str holding a newline, or bytes).
CalibInput = str | os.PathLike | bytes
# Called as progress(done, total) each time one request of `detect_many` finishes.
ProgressCallback = Callable[[int, int], None]

# Statuses that say "not now" rather than "not this": 503 is the service's own (overloaded, or
# the model still loading); 502 and 504 come from a proxy in front of a restarting server.
RETRY_STATUSES = frozenset({502, 503, 504})
DETECT_PATH = f"/{API_VERSION}/detect"
MODEL_PATH = f"/{API_VERSION}/model"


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


# ---------------------------------------------------------------- requests, built and read --


@dataclass
class _Request:
    """One HTTP request, prepared once and sent (perhaps several times) by either client."""

    method: str
    path: str
    params: dict[str, str] = field(default_factory=dict)
    content: bytes | None = None
    files: dict[str, tuple] | None = None
    headers: dict[str, str] = field(default_factory=dict)


def points_payload(points_or_path: PointsInput, point_dims: int | None = None
                   ) -> tuple[bytes, int | None, str]:
    """A point cloud as the bytes of a KITTI .bin -> (body, point_dims to send, a name for it).

    A path is read as it is (the server checks its length); raw bytes are sent untouched; an
    array (N, D) float-convertible with D >= 4 becomes float32 little-endian, C-contiguous rows,
    and D is the point_dims sent unless `point_dims` is given (then it must equal D).
    point_dims None in the result means "the server's default" (4)."""
    if isinstance(points_or_path, np.ndarray):
        arr = points_or_path
        if arr.ndim != 2:
            raise ValueError(f"points must be a 2-D array (N, D), got shape {arr.shape}")
        if arr.shape[1] < 4:
            raise ValueError(f"points need at least 4 columns (x, y, z, reflectance), got shape "
                             f"{arr.shape}")
        if point_dims is not None and point_dims != arr.shape[1]:
            raise ValueError(f"point_dims={point_dims} but the array has {arr.shape[1]} columns")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(f"points must be numeric, got dtype {arr.dtype}")
        body = np.ascontiguousarray(arr, dtype="<f4").tobytes()
        return body, arr.shape[1], f"array{arr.shape[0]}x{arr.shape[1]}.bin"
    if isinstance(points_or_path, (bytes, bytearray, memoryview)):
        return bytes(points_or_path), point_dims, "points.bin"
    if isinstance(points_or_path, (str, os.PathLike)):
        path = Path(points_or_path)
        if not path.is_file():
            raise FileNotFoundError(f"no point cloud file {path}")
        return path.read_bytes(), point_dims, path.name
    raise TypeError(f"points_or_path must be a path, bytes or a NumPy array, got "
                    f"{type(points_or_path).__name__}")


def calib_text(calib: CalibInput) -> str:
    """A KITTI calib given as a path or as its text -> the text.

    A str holding a newline is the text itself (a calib file has 7 lines); any other str, or a
    Path, names a file. bytes are the file's content, UTF-8."""
    if isinstance(calib, (bytes, bytearray)):
        return bytes(calib).decode("utf-8")
    if isinstance(calib, str) and "\n" in calib:
        return calib
    if isinstance(calib, (str, os.PathLike)):
        path = Path(calib)
        if not path.is_file():
            raise FileNotFoundError(f"no calib file {path}")
        return path.read_text()
    raise TypeError(f"calib must be a path or the calib text, got {type(calib).__name__}")


def _bool(v: bool) -> str:
    return "true" if v else "false"


def detect_params(*, score_threshold: float | None = None, nms_iou: float | None = None,
                  classes: str | Iterable[str] | None = None, max_detections: int | None = None,
                  point_dims: int | None = None, reflectance_scale: float | None = None,
                  corners: bool = False, image_width: int | None = None,
                  image_height: int | None = None) -> dict[str, str]:
    """The query string of /v1/detect; options left as None are not sent (the server's defaults
    apply). Ranges are checked by the server, which answers 422 with a sentence."""
    if isinstance(classes, str):
        classes = [c.strip() for c in classes.split(",")]
    values: dict[str, Any] = {
        "score_threshold": score_threshold, "nms_iou": nms_iou,
        "classes": ",".join(c for c in classes if c) if classes is not None else None,
        "max_detections": max_detections, "point_dims": point_dims,
        "reflectance_scale": reflectance_scale,
        "corners": _bool(True) if corners else None,
        "image_width": image_width, "image_height": image_height,
    }
    return {k: str(v) for k, v in values.items() if v is not None}


def _detect_request(points_or_path: PointsInput, calib: CalibInput | None,
                    headers: dict[str, str], options: dict[str, Any]) -> _Request:
    options = dict(options)
    body, dims, name = points_payload(points_or_path, options.pop("point_dims", None))
    params = detect_params(point_dims=dims, **options)
    if calib is None:
        return _Request("POST", DETECT_PATH, params, content=body,
                        headers={**headers, "Content-Type": "application/octet-stream"})
    files = {"points": (name, body, "application/octet-stream"),
             "calib": ("calib.txt", calib_text(calib).encode("utf-8"), "text/plain")}
    return _Request("POST", DETECT_PATH, params, files=files, headers=dict(headers))


def _error_detail(resp: httpx.Response) -> str:
    """The server's sentence from a `{"detail": ...}` body; FastAPI's list-of-errors form and
    non-JSON bodies (a proxy's HTML page) are flattened into one line too."""
    try:
        detail = resp.json().get("detail")
    except (ValueError, AttributeError):
        detail = None
    if isinstance(detail, str) and detail:
        return detail
    if isinstance(detail, list):
        parts = []
        for err in detail:
            if isinstance(err, dict):
                loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("query", "body"))
                parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
            else:
                parts.append(str(err))
        return "; ".join(parts)
    text = " ".join(resp.text.split())[:200]
    return text or resp.reason_phrase or "no detail given"


def retry_after_seconds(value: str | None, now: datetime | None = None) -> float | None:
    """A Retry-After header (delay seconds, or an HTTP date) -> seconds from now, or None when
    absent or unreadable."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    now = now or datetime.now(timezone.utc)
    return max(0.0, (when - now).total_seconds())


def retry_delay(attempt: int, backoff: float, retry_after: float | None,
                max_delay: float) -> float:
    """Seconds to wait before retry number `attempt` (0 for the first): the server's
    Retry-After when it gave one, else backoff * 2**attempt; never more than max_delay, so a
    server asking for minutes cannot stall the caller past its own budget."""
    wait = retry_after if retry_after is not None else backoff * (2 ** attempt)
    return min(max(wait, 0.0), max_delay)


def _check_response(resp: httpx.Response) -> None:
    if resp.is_success:
        return
    raise Yolo3DHTTPError(resp.status_code, _error_detail(resp),
                          retry_after_seconds(resp.headers.get("retry-after")))


def _parse_detect(resp: httpx.Response) -> DetectResponse:
    try:
        return DetectResponse.model_validate(resp.json())
    except (ValueError, ValidationError) as e:  # JSONDecodeError is a ValueError
        raise Yolo3DError(f"the server's answer to {DETECT_PATH} is not a DetectResponse: "
                          f"{str(e).splitlines()[0]}") from None


def _parse_json(resp: httpx.Response, path: str) -> dict:
    try:
        data = resp.json()
    except ValueError:
        raise Yolo3DError(f"the server's answer to {path} is not JSON") from None
    if not isinstance(data, dict):
        raise Yolo3DError(f"the server's answer to {path} is not a JSON object")
    return data


def _base_url(url: str) -> str:
    url = url.strip()
    if not url.startswith(("http://", "https://")):
        raise ValueError(f"url must start with http:// or https://, got {url!r}")
    return url.rstrip("/")


def _check_settings(timeout: float, retries: int, backoff: float, concurrency: int | None = None
                    ) -> None:
    if timeout <= 0:
        raise ValueError(f"timeout must be > 0 seconds, got {timeout}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    if backoff < 0:
        raise ValueError(f"backoff must be >= 0 seconds, got {backoff}")
    if concurrency is not None and concurrency < 1:
        raise ValueError(f"concurrency must be >= 1, got {concurrency}")


def _per_item(calib: CalibInput | Sequence[CalibInput | None] | None, n: int
              ) -> list[CalibInput | None]:
    """`calib` of detect_many: one for every item, or a list/tuple with one per item."""
    if isinstance(calib, (list, tuple)):
        if len(calib) != n:
            raise ValueError(f"calib has {len(calib)} entries for {n} items")
        return list(calib)
    return [calib] * n


def _tqdm_progress(total: int, desc: str):
    """-> (callback, close): a tqdm bar on stderr fed by the callback."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="frame", leave=False)

    def update(done: int, total: int) -> None:
        bar.update(done - bar.n)

    return update, bar.close


class _Common:
    """Settings and the request loop's decisions, shared by both clients."""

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


class Yolo3DClient(_Common):
    """A blocking client of one yolo3d server. Thread-safe: `detect_many` shares it between
    threads, and so may the caller. Use it as a context manager, or call `close()`.

    url: e.g. "http://localhost:8000" (a path prefix behind a proxy is kept).
    timeout: seconds for each of connect, send and read of one attempt.
    retries: extra attempts after a connection error, a timeout or a 502/503/504.
    api_key: sent as 'Authorization: Bearer KEY' when the server requires one.
    backoff: the first retry waits this long, each next one twice as long (unless the server's
        Retry-After says otherwise), at most max_retry_delay seconds."""

    def __init__(self, url: str, timeout: float = 30.0, retries: int = 3,
                 api_key: str | None = None, backoff: float = 0.5, *,
                 max_retry_delay: float = 30.0):
        super().__init__(url, timeout, retries, api_key, backoff, max_retry_delay)
        self._http = httpx.Client(base_url=self.url, timeout=self.timeout)

    def __enter__(self) -> Yolo3DClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, req: _Request) -> httpx.Response:
        """The request, retried as the settings say -> the final answer (any status)."""
        attempt = 0
        while True:
            try:
                resp = self._http.request(req.method, req.path, params=req.params,
                                          content=req.content, files=req.files,
                                          headers=req.headers)
            except httpx.TransportError as e:
                time.sleep(self._transport_failed(req, attempt, e))
            else:
                wait = self._status_retry(req, attempt, resp)
                if wait is None:
                    return resp
                time.sleep(wait)
            attempt += 1

    def detect(self, points_or_path: PointsInput, *, score_threshold: float | None = None,
               nms_iou: float | None = None, classes: str | Iterable[str] | None = None,
               max_detections: int | None = None, point_dims: int | None = None,
               reflectance_scale: float | None = None, corners: bool = False,
               calib: CalibInput | None = None, image_width: int | None = None,
               image_height: int | None = None) -> DetectResponse:
        """Detect objects in one point cloud.

        points_or_path: a KITTI .bin path, its raw bytes (float32 little-endian rows of
            point_dims columns), or an array (N, D>=4) of x, y, z, reflectance[, extra columns]
            in the LiDAR frame (D becomes point_dims).
        score_threshold [0, 1], nms_iou (0, 1], classes ("Car,Cyclist" or a list),
            max_detections >= 1: the server's defaults when None.
        reflectance_scale: the sensor's full-scale reflectance (255 for 0..255 sensors).
        corners: also return each box's 8 corners (8, 3) in the LiDAR frame.
        calib: a KITTI calib (path or text): each detection then carries `camera` (the box in
            camera 2, and its KITTI result line); image_width/height size the 2D boxes.
        -> DetectResponse (detections in the LiDAR frame, point counts, voxels, timings).
        Raises ValueError/FileNotFoundError for input that cannot be sent, Yolo3DHTTPError
        for an error answer, Yolo3DConnectionError when the server stays unreachable."""
        options = dict(score_threshold=score_threshold, nms_iou=nms_iou, classes=classes,
                       max_detections=max_detections, point_dims=point_dims,
                       reflectance_scale=reflectance_scale, corners=corners,
                       image_width=image_width, image_height=image_height)
        resp = self._send(_detect_request(points_or_path, calib, self._headers, options))
        _check_response(resp)
        return _parse_detect(resp)

    def detect_many(self, items: Iterable[PointsInput], concurrency: int = 4, *,
                    calib: CalibInput | Sequence[CalibInput | None] | None = None,
                    progress: bool | ProgressCallback = False,
                    return_exceptions: bool = False, **options: Any) -> list:
        """`detect` for each item with up to `concurrency` requests in flight (threads).

        -> list[DetectResponse] in the order of `items`. calib: one for all items, or a
        list/tuple with one (or None) per item. progress: True for a tqdm bar on stderr, or a
        callback progress(done, total). The first failure is raised (the requests not started
        yet are dropped; a Yolo3DError's `item` says which input failed) unless
        return_exceptions, which puts each failure's exception in its item's place instead.
        options: those of `detect`."""
        items = list(items)
        _check_settings(self.timeout, self.retries, self.backoff, concurrency)
        calibs = _per_item(calib, len(items))
        callback, close_bar = _progress_hooks(progress, len(items))
        results: list[Any] = [None] * len(items)
        done = 0

        def one(i: int):
            return self.detect(items[i], calib=calibs[i], **options)

        pool = ThreadPoolExecutor(max_workers=min(concurrency, max(len(items), 1)),
                                  thread_name_prefix="yolo3d-detect")
        try:
            futures = {pool.submit(one, i): i for i in range(len(items))}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    results[i] = fut.result()
                except Exception as e:
                    if isinstance(e, Yolo3DError):
                        e.item = i
                    if not return_exceptions:
                        raise
                    results[i] = e
                done += 1  # counted here, in the calling thread, so the callback needs no lock
                if callback:
                    callback(done, len(items))
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            if close_bar:
                close_bar()
        return results

    def model_info(self) -> dict:
        """GET /v1/model -> the served model: name, preset, hash, runtime, manifest (dict)..."""
        resp = self._send(_Request("GET", MODEL_PATH, headers=self._headers))
        _check_response(resp)
        return _parse_json(resp, MODEL_PATH)

    def health(self) -> bool:
        """Whether the server process answers /healthz (one try, no retries)."""
        return self._probe("/healthz")

    def ready(self) -> bool:
        """Whether the model is loaded and the server takes requests (/readyz; one try)."""
        return self._probe("/readyz")

    def _probe(self, path: str) -> bool:
        try:
            return self._http.get(path, headers=self._headers).status_code == 200
        except httpx.TransportError:
            return False


class AsyncYolo3DClient(_Common):
    """The asyncio twin of `Yolo3DClient`: the same arguments and methods, awaited.

        async with AsyncYolo3DClient("http://localhost:8000") as client:
            results = await client.detect_many(paths, concurrency=8)
    """

    def __init__(self, url: str, timeout: float = 30.0, retries: int = 3,
                 api_key: str | None = None, backoff: float = 0.5, *,
                 max_retry_delay: float = 30.0):
        super().__init__(url, timeout, retries, api_key, backoff, max_retry_delay)
        self._http = httpx.AsyncClient(base_url=self.url, timeout=self.timeout)

    async def __aenter__(self) -> AsyncYolo3DClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _send(self, req: _Request) -> httpx.Response:
        attempt = 0
        while True:
            try:
                resp = await self._http.request(req.method, req.path, params=req.params,
                                                content=req.content, files=req.files,
                                                headers=req.headers)
            except httpx.TransportError as e:
                await asyncio.sleep(self._transport_failed(req, attempt, e))
            else:
                wait = self._status_retry(req, attempt, resp)
                if wait is None:
                    return resp
                await asyncio.sleep(wait)
            attempt += 1

    async def detect(self, points_or_path: PointsInput, *, score_threshold: float | None = None,
                     nms_iou: float | None = None, classes: str | Iterable[str] | None = None,
                     max_detections: int | None = None, point_dims: int | None = None,
                     reflectance_scale: float | None = None, corners: bool = False,
                     calib: CalibInput | None = None, image_width: int | None = None,
                     image_height: int | None = None) -> DetectResponse:
        """As `Yolo3DClient.detect`; files are read in a worker thread, off the event loop."""
        options = dict(score_threshold=score_threshold, nms_iou=nms_iou, classes=classes,
                       max_detections=max_detections, point_dims=point_dims,
                       reflectance_scale=reflectance_scale, corners=corners,
                       image_width=image_width, image_height=image_height)
        req = await asyncio.to_thread(_detect_request, points_or_path, calib, self._headers,
                                      options)
        resp = await self._send(req)
        _check_response(resp)
        return _parse_detect(resp)

    async def detect_many(self, items: Iterable[PointsInput], concurrency: int = 4, *,
                          calib: CalibInput | Sequence[CalibInput | None] | None = None,
                          progress: bool | ProgressCallback = False,
                          return_exceptions: bool = False, **options: Any) -> list:
        """As `Yolo3DClient.detect_many`, with asyncio tasks and a semaphore of `concurrency`.
        On the first failure (without return_exceptions) the other requests are cancelled."""
        items = list(items)
        _check_settings(self.timeout, self.retries, self.backoff, concurrency)
        calibs = _per_item(calib, len(items))
        callback, close_bar = _progress_hooks(progress, len(items))
        sem = asyncio.Semaphore(concurrency)
        done = 0

        async def one(i: int):
            nonlocal done
            async with sem:
                try:
                    result = await self.detect(items[i], calib=calibs[i], **options)
                except Exception as e:
                    if isinstance(e, Yolo3DError):
                        e.item = i
                    if not return_exceptions:
                        raise
                    result = e
            done += 1
            if callback:
                callback(done, len(items))
            return result

        tasks = [asyncio.ensure_future(one(i)) for i in range(len(items))]
        try:
            return list(await asyncio.gather(*tasks))
        except BaseException:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            raise
        finally:
            if close_bar:
                close_bar()

    async def model_info(self) -> dict:
        resp = await self._send(_Request("GET", MODEL_PATH, headers=self._headers))
        _check_response(resp)
        return _parse_json(resp, MODEL_PATH)

    async def health(self) -> bool:
        return await self._probe("/healthz")

    async def ready(self) -> bool:
        return await self._probe("/readyz")

    async def _probe(self, path: str) -> bool:
        try:
            return (await self._http.get(path, headers=self._headers)).status_code == 200
        except httpx.TransportError:
            return False


def _progress_hooks(progress: bool | ProgressCallback, total: int
                    ) -> tuple[ProgressCallback | None, Callable[[], None] | None]:
    """detect_many's `progress` -> (callback or None, closer or None)."""
    if callable(progress):
        return progress, None
    if progress:
        return _tqdm_progress(total, "detect")
    return None, None
