"""A pipeline's result -> the answer of POST /v1/detect (server.schemas.DetectResponse), and the
model's part of GET /v1/model's, built in one place for the HTTP routes and for `yolo3d detect
--model` (client/local.py), which gives the same answers without a server."""
from __future__ import annotations

import numpy as np

from yolo3d.model import geometry, kitti
from yolo3d.server.pipeline import Pipeline, PipelineResult
from yolo3d.server.request import CloudInput
from yolo3d.server.schemas import (CameraBox, DetectResponse, Detection, InputInfo, ModelRef,
                                   PointCounts, Timings)
from yolo3d.server.service import ClientError


def model_summary(pipeline: Pipeline) -> dict:
    """What GET /v1/model says of the model: name, preset, hash, runtime, provider, precision,
    classes and the bundle's manifest (the route adds the service's limits)."""
    return {"name": pipeline.bundle.name, "preset": pipeline.config.preset,
            "hash": pipeline.bundle.hash, "runtime": pipeline.runtime,
            "provider": pipeline.provider, "precision": pipeline.precision,
            "classes": list(pipeline.config.classes), "manifest": pipeline.bundle.manifest}


def build_response(result: PipelineResult, pipeline: Pipeline, corners: bool,
              timings: dict[str, float], cloud: CloudInput,
              sensor_height: float | None) -> DetectResponse:
    """The pipeline's result -> the answer: boxes (N, 7) as detections, their corners (N, 8, 3)
    when asked for, their camera boxes when the result has labels, counts and timings, and how
    the upload was read. The rows the reader dropped count as received and dropped."""
    det, vox, cfg = result.detections, result.voxels, pipeline.config
    names = [cfg.classes[c] for c in det.classes]
    box_corners = geometry.lidar_box_corners(det.boxes) if corners and len(det) else None
    camera = _camera_boxes(result.labels) if result.labels is not None and len(det) else None
    detections = []
    for i, name in enumerate(names):
        x, y, z, l, w, h, yaw = (float(v) for v in det.boxes[i])
        detections.append(Detection(
            cls=name, score=min(1.0, max(0.0, float(det.scores[i]))), x=x, y=y, z=z, l=l, w=w, h=h,
            yaw=yaw, corners=box_corners[i].tolist() if box_corners is not None else None,
            camera=camera[i] if camera else None))
    info, dropped = cloud.info, cloud.info.points_dropped
    return DetectResponse(
        detections=detections,
        points=PointCounts(received=vox.points_received + dropped, kept=vox.points_kept,
                           dropped_invalid=vox.points_nonfinite + dropped),
        voxels=len(vox.coords),
        timings_ms=Timings.model_validate({k: round(v, 3) for k, v in timings.items()}),
        model=ModelRef(name=pipeline.bundle.name, preset=cfg.preset, hash=pipeline.bundle.hash,
                       runtime=pipeline.runtime),
        input=InputInfo(format=info.format, encoding=info.encoding, fields=list(info.fields),
                        reflectance_field=info.reflectance_field,
                        reflectance_scale=info.reflectance_scale,
                        reflectance_scale_auto=info.reflectance_scale_auto,
                        points_dropped=dropped, sensor_height=sensor_height,
                        transform=cloud.transform.tolist() if cloud.transform is not None else None,
                        warnings=list(info.warnings)),
    )


def _camera_boxes(labels: kitti.Labels) -> list[CameraBox]:
    """KITTI result labels (N) -> their camera boxes, each with its result-file line."""
    if not all(np.isfinite(a).all() for a in (labels.bbox, labels.location, labels.dimensions,
                                               labels.rotation_y, labels.alpha, labels.truncated)):
        # Finite matrices can still overflow float64 (entries near 1e308).
        raise ClientError(400, "the calib part maps the boxes to non-finite camera "
                               "coordinates: its matrices overflow float64")
    lines = kitti.format_labels(labels).splitlines()
    return [CameraBox(bbox=labels.bbox[i].tolist(), location=labels.location[i].tolist(),
                      dimensions=labels.dimensions[i].tolist(),
                      rotation_y=float(labels.rotation_y[i]), alpha=float(labels.alpha[i]),
                      truncated=float(labels.truncated[i]), kitti_line=lines[i])
            for i in range(len(labels))]
