"""The Open Inference Protocol (KServe v2, Triton's HTTP API) beside /v1, on its own router:

    GET  /v2                          server metadata
    GET  /v2/health/live              the process answers              (open, as /healthz)
    GET  /v2/health/ready             the model is loaded and warm     (open, as /readyz)
    GET  /v2/models/{name}            the model's metadata: its input and output tensors
    GET  /v2/models/{name}/ready      whether it can infer now
    POST /v2/models/{name}/infer      points in, boxes out

so that a Triton or KServe client (tritonclient, KServe's InferenceRESTClient) talks to yolo3d
as to any model server. {name} is the bundle's name (a version, the bundle's hash, may be named
as /versions/{hash}).

The one input is `points`, FP32 [N, 4] (x, y, z, reflectance 0..1, KITTI's LiDAR frame), in
JSON (`data`, flat or nested) or in the binary tensor extension (the JSON header's length in
`Inference-Header-Content-Length`, the raw little-endian bytes after it: tritonclient's
default). The outputs are `boxes` FP32 [M, 7] (x, y, z, l, w, h, yaw, as /v1's detections),
`scores` FP32 [M] and `classes` BYTES [M] (class names), each in JSON or binary as the request
asks (`binary_data` per output, or `binary_data_output` for all). The request's `parameters`
take /v1/detect's options by their names (score_threshold, nms_iou, classes, max_detections,
reflectance_scale, sensor_height, extrinsic), checked by the same DetectQuery.

Errors are the protocol's `{"error": "..."}` (the app's ClientError handler answers /v2 so),
with /v1's statuses: 400 for a request that is
not one, 404 for another model, 413 for too many points, 422 for a bad option, 503 (and
Retry-After) when busy or loading. The same admission gate and pipeline serve both APIs.
"""
from __future__ import annotations

import struct
import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from yolo3d import pointcloud, sensor_frame
from yolo3d.server.pipeline import Pipeline, PipelineResult
from yolo3d.server.request import (DetectQuery, describe_errors, detect_options,
                                   input_transform, read_body)
from yolo3d.server.schemas import API_VERSION
from yolo3d.server.service import ClientError, ServiceDep, admit, ready_pipeline, require_key

HEADER_LENGTH = "Inference-Header-Content-Length"
POINTS = "points"
POINT_COLUMNS = 4
OUTPUTS = ("boxes", "scores", "classes")
BOX_COLUMNS = 7
# The /v1 options an inference request may carry as parameters; the rest of DetectQuery
# (format, point_dims, corners, image size) describes files and camera boxes, which v2 has not.
OPTIONS = ("score_threshold", "nms_iou", "classes", "max_detections", "reflectance_scale",
           "sensor_height", "extrinsic")
# Parameters a Triton client may send that mean nothing here (scheduling, sequences).
IGNORED = ("binary_data_output", "priority", "timeout", "sequence_id", "sequence_start",
           "sequence_end", "headers")
_BYTES_PER_FP32 = 4
_LENGTH_PREFIX = struct.Struct("<I")  # BYTES elements in binary: a 4-byte length, then the bytes


# ---- wire models --------------------------------------------------------------------------

class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int] = Field(description="-1 for a dimension of any size")


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class RequestInput(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: Any = None


class RequestOutput(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    parameters: dict[str, Any] | None = None


class InferenceRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str | None = None
    parameters: dict[str, Any] | None = None
    inputs: list[RequestInput]
    outputs: list[RequestOutput] | None = None


class ResponseOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list | None = None


class InferenceResponse(BaseModel):
    model_name: str
    model_version: str | None = None
    id: str | None = None
    parameters: dict[str, Any] | None = None
    outputs: list[ResponseOutput]


class ErrorBody(BaseModel):
    error: str


ERRORS = {code: {"model": ErrorBody} for code in (400, 401, 404, 408, 413, 422, 503)}

v2 = APIRouter()
v2_models = APIRouter(dependencies=[Depends(require_key)])


def model_pipeline(name: str, service: ServiceDep, version: str | None = None) -> Pipeline:
    """The pipeline of the model a /v2/models path names (and its version, the bundle's hash):
    503 before it is loaded, 404 for another. A refusal reaches the app's ClientError handler,
    which answers /v2 in the protocol's shape ({"error": ...}) and counts it as /v1's."""
    pipeline = ready_pipeline(service)
    if name != pipeline.bundle.name:
        raise ClientError(404, f"no model {name!r}: this server serves {pipeline.bundle.name!r}")
    if version is not None and version != pipeline.bundle.hash:
        raise ClientError(404, f"model {name!r} has no version {version!r}: its one version is "
                               f"{pipeline.bundle.hash!r}")
    return pipeline


ModelDep = Annotated[Pipeline, Depends(model_pipeline)]


# ---- health and metadata ------------------------------------------------------------------

@v2.get("/v2", response_model=ServerMetadata)
async def server_metadata() -> ServerMetadata:
    return ServerMetadata(name="yolo3d", version=API_VERSION, extensions=["binary_tensor_data"])


@v2.get("/v2/health/live")
async def live() -> dict:
    return {"live": True}


@v2.get("/v2/health/ready", responses={503: {"model": ErrorBody}})
async def ready(service: ServiceDep):
    if not service.ready:
        return JSONResponse({"ready": False}, status_code=503,
                            headers={"Retry-After": str(service.settings.retry_after_s)})
    return {"ready": True}


@v2_models.get("/v2/models/{name}", response_model=ModelMetadata, responses=ERRORS)
@v2_models.get("/v2/models/{name}/versions/{version}", response_model=ModelMetadata,
               responses=ERRORS)
async def model_metadata(pipeline: ModelDep) -> ModelMetadata:
    """The model's tensors: `points` FP32 [-1, 4] in; boxes, scores, classes out."""
    return ModelMetadata(
        name=pipeline.bundle.name, versions=[pipeline.bundle.hash],
        platform=f"yolo3d_{pipeline.config.preset}_onnxruntime",
        inputs=[TensorMetadata(name=POINTS, datatype="FP32", shape=[-1, POINT_COLUMNS])],
        outputs=[TensorMetadata(name="boxes", datatype="FP32", shape=[-1, BOX_COLUMNS]),
                 TensorMetadata(name="scores", datatype="FP32", shape=[-1]),
                 TensorMetadata(name="classes", datatype="BYTES", shape=[-1])])


@v2_models.get("/v2/models/{name}/ready", responses=ERRORS)
@v2_models.get("/v2/models/{name}/versions/{version}/ready", responses=ERRORS)
async def model_ready(pipeline: ModelDep) -> dict:
    return {"name": pipeline.bundle.name, "ready": True}


# ---- inference ----------------------------------------------------------------------------

@v2_models.post("/v2/models/{name}/infer", response_model=InferenceResponse, responses=ERRORS)
@v2_models.post("/v2/models/{name}/versions/{version}/infer", response_model=InferenceResponse,
                responses=ERRORS)
async def infer(request: Request, service: ServiceDep, pipeline: ModelDep):
    """Detect objects in one point cloud, `points` FP32 [N, 4]."""
    settings, gate = service.settings, service.gate
    admit(service)
    try:
        t0 = time.perf_counter()
        body = await read_body(request, settings)
        req, binary = parse_request(body, request.headers.get(HEADER_LENGTH))
        wanted = requested_outputs(req)
        query = _query(req.parameters)
        options = detect_options(query, pipeline)
        transform = input_transform(query, pipeline)
        points = request_points(req, binary, settings.max_points)
        pointcloud.scale_reflectance(points, query.reflectance_scale)
        points = sensor_frame.apply_transform(points, transform)
        parse_ms = (time.perf_counter() - t0) * 1e3
        result = await gate.run(pipeline.run, points, options)
    finally:
        gate.leave()
    timings = {"parse": parse_ms, **result.timings_ms, "total": (time.perf_counter() - t0) * 1e3}
    service.metrics.stage_times(timings)
    return response(req, wanted, result, pipeline)


def parse_request(body: bytes, header_length: str | None) -> tuple[InferenceRequest, bytes]:
    """A body -> (the JSON request, the binary tensor data after it: b"" without the
    extension). 400 for a header length that is not a number within the body, JSON that does
    not parse, or a request not in the protocol's shape."""
    if header_length is None:
        head, binary = body, b""
    else:
        if not header_length.isdigit() or int(header_length) > len(body):
            raise ClientError(400, f"{HEADER_LENGTH} {header_length!r} is not a length within "
                                   f"the body of {len(body)} bytes")
        head, binary = body[:int(header_length)], body[int(header_length):]
    try:
        return InferenceRequest.model_validate_json(head), binary
    except ValidationError as e:
        parts = []
        for err in e.errors()[:5]:
            where = ".".join(str(x) for x in err.get("loc", ()))
            parts.append(f"{where}: {err.get('msg')}" if where else str(err.get("msg")))
        raise ClientError(400, "not an inference request: " + "; ".join(parts)) from None


def requested_outputs(req: InferenceRequest) -> list[RequestOutput]:
    """The outputs to answer with, in order: those named (400 for a name the model has not, or
    one named twice), else all three."""
    if req.outputs is None:
        return [RequestOutput(name=n) for n in OUTPUTS]
    names = [o.name for o in req.outputs]
    unknown = [n for n in names if n not in OUTPUTS]
    if unknown or len(set(names)) != len(names):
        raise ClientError(400, f"outputs: {names} asks for "
                               f"{'unknown ' + ', '.join(unknown) if unknown else 'one twice'}; "
                               f"the model gives {', '.join(OUTPUTS)}")
    return req.outputs


def _query(parameters: dict[str, Any] | None) -> DetectQuery:
    """The request's parameters -> /v1's options (unknown names: 422, as on /v1)."""
    given = {k: v for k, v in (parameters or {}).items() if k not in IGNORED}
    unknown = sorted(set(given) - set(OPTIONS))
    if unknown:
        raise ClientError(422, f"parameters: unknown {', '.join(unknown)}; the options are "
                               f"{', '.join(OPTIONS)}")
    try:
        return DetectQuery.model_validate(given)
    except ValidationError as e:
        raise ClientError(422, "parameters: " + describe_errors(e.errors())) from None


def request_points(req: InferenceRequest, binary: bytes, max_points: int) -> np.ndarray:
    """The request's `points` -> (N, 4) float32 (NaN / Inf rows kept: the voxelizer drops and
    counts them, as for a .bin). 400 for a tensor that is not FP32 [N, 4] or whose data does
    not fill its shape, 413 past max_points."""
    if [i.name for i in req.inputs] != [POINTS]:
        raise ClientError(400, f"inputs: the model takes one tensor, {POINTS!r} (FP32 [N, 4]); "
                               f"got {[i.name for i in req.inputs]}")
    tensor = req.inputs[0]
    if tensor.datatype != "FP32":
        raise ClientError(400, f"inputs.points: datatype {tensor.datatype}, the model takes FP32")
    shape = tensor.shape
    if len(shape) != 2 or shape[1] != POINT_COLUMNS or shape[0] < 0:
        raise ClientError(400, f"inputs.points: shape {shape}, the model takes [N, 4] (x, y, z, "
                               "reflectance)")
    n = shape[0]
    if n > max_points:
        raise ClientError(413, f"{n} points is over the limit of {max_points}")
    size = (tensor.parameters or {}).get("binary_data_size")
    want = n * POINT_COLUMNS * _BYTES_PER_FP32
    if size is not None:
        if tensor.data is not None:
            raise ClientError(400, "inputs.points: both data and binary_data_size")
        if size != want or len(binary) != want:
            raise ClientError(400, f"inputs.points: [{n}, 4] FP32 is {want} bytes; "
                                   f"binary_data_size says {size}, {len(binary)} follow the "
                                   "JSON header")
        return np.frombuffer(binary, dtype="<f4").reshape(n, POINT_COLUMNS).copy()
    if binary:
        raise ClientError(400, f"{len(binary)} bytes follow the JSON header, but no input "
                               "names a binary_data_size")
    if tensor.data is None:
        raise ClientError(400, "inputs.points: no data (give `data`, or the binary extension's "
                               "binary_data_size)")
    try:
        with np.errstate(over="ignore"):
            flat = np.asarray(tensor.data, dtype=np.float32).reshape(-1)
    except (TypeError, ValueError):
        raise ClientError(400, "inputs.points: data must be numbers (a flat or nested list)"
                          ) from None
    if flat.size != n * POINT_COLUMNS:
        raise ClientError(400, f"inputs.points: shape [{n}, 4] needs {n * POINT_COLUMNS} values, "
                               f"data holds {flat.size}")
    return flat.reshape(n, POINT_COLUMNS)


def response(req: InferenceRequest, wanted: list[RequestOutput], result: PipelineResult,
             pipeline: Pipeline) -> Response:
    """The detections as the protocol's outputs, `wanted` (requested_outputs), each in JSON or
    binary as the request asked (the JSON header first, then each binary output's bytes, in
    order)."""
    det = result.detections
    classes = [pipeline.config.classes[c] for c in det.classes]
    tensors: dict[str, tuple[str, list[int], np.ndarray | list[str]]] = {
        "boxes": ("FP32", [len(det), BOX_COLUMNS], det.boxes.astype("<f4").reshape(-1, 7)),
        "scores": ("FP32", [len(det)], np.clip(det.scores, 0.0, 1.0).astype("<f4")),
        "classes": ("BYTES", [len(det)], classes),
    }
    all_binary = bool((req.parameters or {}).get("binary_data_output", False))
    outputs, blobs = [], []
    for out in wanted:
        datatype, shape, values = tensors[out.name]
        binary = bool((out.parameters or {}).get("binary_data", all_binary))
        if binary:
            blob = _bytes_blob(values) if datatype == "BYTES" else values.tobytes()
            blobs.append(blob)
            outputs.append(ResponseOutput(name=out.name, shape=shape, datatype=datatype,
                                          parameters={"binary_data_size": len(blob)}))
        else:
            data = list(values) if datatype == "BYTES" else values.reshape(-1).tolist()
            outputs.append(ResponseOutput(name=out.name, shape=shape, datatype=datatype,
                                          data=data))
    answer = InferenceResponse(model_name=pipeline.bundle.name,
                               model_version=pipeline.bundle.hash, id=req.id, outputs=outputs)
    head = answer.model_dump_json(exclude_none=True).encode()
    if not blobs:
        return Response(head, media_type="application/json")
    return Response(head + b"".join(blobs), media_type="application/octet-stream",
                    headers={HEADER_LENGTH: str(len(head))})


def _bytes_blob(values: list[str]) -> bytes:
    """BYTES elements in the binary extension: each a 4-byte little-endian length, then it."""
    out = bytearray()
    for v in values:
        raw = v.encode()
        out += _LENGTH_PREFIX.pack(len(raw)) + raw
    return bytes(out)
