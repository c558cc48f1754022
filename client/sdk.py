"""The Python SDK of the yolo3d service: `Yolo3DClient` (blocking) and `AsyncYolo3DClient`.

    with Yolo3DClient("http://localhost:8000") as client:
        result = client.detect("000001.bin", score_threshold=0.4)   # -> DetectResponse
        for d in result.detections:
            print(d.cls, d.score, d.x, d.y, d.z, d.yaw)

Both clients parse answers into their own models (`client.models`, checked against the
server's OpenAPI schema by tests/client/test_models.py) and import nothing else of the project:
no torch, no onnxruntime, no FastAPI. A request that fails for a passing reason (the server
unreachable, a timeout, 502/503/504) is retried with exponential backoff, honouring the
server's Retry-After; a 4xx is the caller's mistake and raised at once.

The parts of a call live beside this module: what is sent (client.payload), when a request is
retried (client.retry) and the settings both clients decide it by (client.policy), how an
answer is read (client.responses), what is raised (client.errors) and detect_many's progress
(client.progress). Their public names were first defined here and are imported here still
(__all__), so that `from yolo3d.client.sdk import ...` keeps working.
"""
from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Any

import httpx

from yolo3d.client.errors import Yolo3DConnectionError, Yolo3DError, Yolo3DHTTPError
from yolo3d.client.models import DetectResponse
from yolo3d.client.payload import (
    DETECT_PATH,
    MODEL_PATH,
    CalibInput,
    CloudPayload,
    ExtrinsicInput,
    PointsInput,
    _detect_request,
    _per_item,
    _Request,
    calib_text,
    cloud_payload,
    detect_params,
    points_payload,
)
from yolo3d.client.policy import _check_settings, _ConnectionPolicy, log
from yolo3d.client.progress import ProgressCallback, _progress_hooks
from yolo3d.client.responses import _check_response, _parse_detect, _parse_json
from yolo3d.client.retry import RETRY_STATUSES, retry_after_seconds, retry_delay

__all__ = [
    "Yolo3DClient", "AsyncYolo3DClient",
    "Yolo3DError", "Yolo3DHTTPError", "Yolo3DConnectionError",
    "PointsInput", "CalibInput", "ExtrinsicInput", "ProgressCallback", "DETECT_PATH",
    "MODEL_PATH", "points_payload", "cloud_payload", "CloudPayload", "calib_text", "detect_params",
    "RETRY_STATUSES", "retry_after_seconds", "retry_delay",
    "DetectResponse", "log",
]


class Yolo3DClient(_ConnectionPolicy):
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
               reflectance_scale: float | str | None = None, corners: bool = False,
               calib: CalibInput | None = None, image_width: int | None = None,
               image_height: int | None = None, input_format: str | None = None,
               sensor_height: float | None = None,
               extrinsic: ExtrinsicInput | None = None) -> DetectResponse:
        """Detect objects in one point cloud.

        points_or_path: a path to a .bin, .pcd, .ply, .npy or .npz (sent as it is, with its
            format's media type: the server reads it), a file's raw bytes (a .bin's: float32
            little-endian rows of point_dims columns, unless input_format names another), or
            an array (N, D>=4) of x, y, z, reflectance[, extra columns] (D becomes point_dims).
        input_format: bin, pcd, ply, npy or npz, for a path whose suffix says otherwise, or
            bytes that are not a .bin.
        score_threshold [0, 1], nms_iou (0, 1], classes ("Car,Cyclist" or a list),
            max_detections >= 1: the server's defaults when None.
        reflectance_scale: "auto" (the server's default: 255 when the largest reflectance is
            above 1, else 1) or the sensor's full scale (255 for 0..255, 1 to keep it).
        sensor_height: metres from the road up to a level sensor (the model's is 1.73 m);
            extrinsic: instead, a 4x4 rigid sensor -> KITTI LiDAR transform (an array, or an
            .npy / text file). Boxes come back in the model's frame; `input.transform` of
            the answer is the 4x4 applied.
        corners: also return each box's 8 corners (8, 3) in the LiDAR frame.
        calib: a KITTI calib (path or text): each detection then carries `camera` (the box in
            camera 2, and its KITTI result line); image_width/height size the 2D boxes.
        -> DetectResponse (detections in the LiDAR frame, point counts, voxels, timings).
        Raises ValueError/FileNotFoundError for input that cannot be sent, Yolo3DHTTPError
        for an error answer, Yolo3DConnectionError when the server stays unreachable."""
        options = dict(score_threshold=score_threshold, nms_iou=nms_iou, classes=classes,
                       max_detections=max_detections, point_dims=point_dims,
                       reflectance_scale=reflectance_scale, corners=corners,
                       image_width=image_width, image_height=image_height,
                       input_format=input_format, sensor_height=sensor_height,
                       extrinsic=extrinsic)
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


class AsyncYolo3DClient(_ConnectionPolicy):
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
                     reflectance_scale: float | str | None = None, corners: bool = False,
                     calib: CalibInput | None = None, image_width: int | None = None,
                     image_height: int | None = None, input_format: str | None = None,
                     sensor_height: float | None = None,
                     extrinsic: ExtrinsicInput | None = None) -> DetectResponse:
        """As `Yolo3DClient.detect`; files are read in a worker thread, off the event loop."""
        options = dict(score_threshold=score_threshold, nms_iou=nms_iou, classes=classes,
                       max_detections=max_detections, point_dims=point_dims,
                       reflectance_scale=reflectance_scale, corners=corners,
                       image_width=image_width, image_height=image_height,
                       input_format=input_format, sensor_height=sensor_height,
                       extrinsic=extrinsic)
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
