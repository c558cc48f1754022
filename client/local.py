"""The detector in this process, for `yolo3d detect --model BUNDLE`: no server, the same answer.

    with LocalDetector("server/bundles/default") as detector:
        result = detector.detect("000001.pcd", score_threshold=0.4)   # -> DetectResponse

`detect` takes what `Yolo3DClient.detect` takes and gives what it gives (the client's
DetectResponse), because it does what a request does on the server, in the server's own code:
the options are the query string the SDK would send, checked by the server's DetectQuery; the
cloud is the body it would send, read by the server's read_points; the pipeline runs it; the
answer is built by server.answer, serialised and parsed by the client's models. Only HTTP is
left out. A request the server would refuse with a 4xx raises LocalRequestError (a ValueError)
with the server's sentence.

It needs what the server needs (onnxruntime, FastAPI's pydantic models: the `serve` extra),
imported when a LocalDetector is made, so the client still installs and imports without them.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from yolo3d.client.models import DetectResponse
from yolo3d.client.payload import CalibInput, PointsInput, calib_text, cloud_payload, detect_params


class LocalRequestError(ValueError):
    """What the server would have refused with a 4xx; `status` is that code, the message its
    sentence."""

    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status, self.detail = status, detail


class LocalDetector:
    """A bundle on a runtime in this process. model: a bundle folder (None: the shipped one);
    provider / precision / threads as `yolo3d serve` takes them. The limits (max_points) are
    the server's settings, YOLO3D_* variables included. ImportError naming the extra when
    onnxruntime or FastAPI is missing; BundleError / ValueError for a bundle that cannot run."""

    def __init__(self, model: str | os.PathLike | None = None, provider: str = "auto",
                 precision: str = "auto", threads: int | None = None):
        try:
            from yolo3d.server.pipeline import Pipeline
            from yolo3d.server.settings import Settings
        except ImportError as e:
            raise ImportError(f"detecting without a server (--model) needs the server's "
                              f"packages ({e.name} is missing): pip install 'yolo3d[serve]'",
                              name=e.name) from None
        self.settings = Settings(model=Path(model) if model is not None else None,
                                 provider=provider, precision=precision, threads=threads)
        self.pipeline = Pipeline(self.settings.model, provider=provider, precision=precision,
                                 threads=threads)

    def __enter__(self) -> LocalDetector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Nothing to release but the sessions, which go with the object; kept so that it
        is used as the SDK's clients are."""

    def model_info(self) -> dict:
        """What GET /v1/model answers about the bundle: name, preset, hash, runtime, manifest."""
        from yolo3d.server.answer import model_summary

        return model_summary(self.pipeline)

    def detect(self, points_or_path: PointsInput, *, calib: CalibInput | None = None,
               **options: Any) -> DetectResponse:
        """One cloud -> DetectResponse, as Yolo3DClient.detect (its arguments: the options of
        detect_params, input_format, point_dims, calib). LocalRequestError for what the server
        would refuse, ValueError / FileNotFoundError for input the SDK cannot send."""
        from pydantic import ValidationError

        from yolo3d.server.answer import build_response
        from yolo3d.server.request import (DetectQuery, Upload, describe_errors, detect_options,
                                           input_transform, parse_calib, read_points)
        from yolo3d.server.service import ClientError

        options = dict(options)
        cloud = cloud_payload(points_or_path, options.get("input_format"),
                              options.pop("point_dims", None))
        params = detect_params(point_dims=cloud.point_dims, **options)
        try:
            query = DetectQuery.model_validate(params)
        except ValidationError as e:
            raise LocalRequestError(422, "invalid request: " + describe_errors(e.errors())
                                    ) from None
        pipeline = self.pipeline
        try:
            t0 = time.perf_counter()
            run_options = detect_options(query, pipeline)
            transform = input_transform(query, pipeline)
            upload = Upload(cloud.body, cloud.media_type, cloud.name,
                            calib_text(calib) if calib is not None else None)
            read = read_points(upload, query, transform, self.settings)
            parsed_calib = parse_calib(upload.calib) if upload.calib is not None else None
            parse_ms = (time.perf_counter() - t0) * 1e3
            result = pipeline.run(read.points, run_options, parsed_calib,
                                  (query.image_width, query.image_height))
            timings = {"parse": parse_ms, **result.timings_ms,
                       "total": (time.perf_counter() - t0) * 1e3}
            answer = build_response(result, pipeline, query.corners, timings, read,
                                    query.sensor_height)
        except ClientError as e:
            raise LocalRequestError(e.status, e.detail) from None
        return DetectResponse.model_validate_json(
            answer.model_dump_json(by_alias=True, exclude_none=True))
