"""The Open Inference Protocol (KServe v2) beside /v1, spoken by the real `tritonclient[http]`
against the session's real `yolo3d serve` on localhost: health, metadata, readiness, and
inference in both JSON and the binary tensor extension, which give /v1/detect's boxes; and the
protocol's errors for what a client gets wrong."""
from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from tests.clouds import kitti_points
from yolo3d.client import Yolo3DClient

THRESHOLD = 0.2


@pytest.fixture(scope="module")
def points(kitti_root) -> np.ndarray:
    return kitti_points(kitti_root / "training" / "velodyne" / "000001.bin")


@pytest.fixture(scope="module")
def client(server_url):
    c = triton.InferenceServerClient(server_url.removeprefix("http://"))
    yield c
    c.close()


@pytest.fixture(scope="module")
def v1(server_url, points):
    with Yolo3DClient(server_url) as c:
        return c.model_info(), c.detect(points, score_threshold=THRESHOLD)


def _infer(client, name, points, binary_in=True, binary_out=True, outputs=("boxes", "scores",
           "classes"), **parameters):
    tensor = triton.InferInput("points", list(points.shape), "FP32")
    tensor.set_data_from_numpy(points, binary_data=binary_in)
    wanted = [triton.InferRequestedOutput(n, binary_data=binary_out) for n in outputs]
    return client.infer(name, [tensor], outputs=wanted, parameters=parameters or None)


def test_health_and_metadata(client, v1):
    info, _ = v1
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready(info["name"])
    assert client.is_model_ready(info["name"], model_version=info["hash"])
    assert not client.is_model_ready("another-model")
    meta = client.get_model_metadata(info["name"])
    assert meta["name"] == info["name"] and meta["versions"] == [info["hash"]]
    assert meta["inputs"] == [{"name": "points", "datatype": "FP32", "shape": [-1, 4]}]
    assert [(o["name"], o["datatype"], o["shape"]) for o in meta["outputs"]] == [
        ("boxes", "FP32", [-1, 7]), ("scores", "FP32", [-1]), ("classes", "BYTES", [-1])]
    assert "binary_tensor_data" in client.get_server_metadata()["extensions"]


@pytest.mark.parametrize("binary_in,binary_out", [(True, True), (False, False), (True, False)])
def test_inference_gives_the_v1_boxes(client, v1, points, binary_in, binary_out):
    info, want = v1
    result = _infer(client, info["name"], points, binary_in, binary_out,
                    score_threshold=THRESHOLD)
    boxes, scores = result.as_numpy("boxes"), result.as_numpy("scores")
    classes = [c.decode() if isinstance(c, bytes) else c for c in result.as_numpy("classes")]
    assert boxes.dtype == np.float32 and boxes.shape == (len(want.detections), 7)
    assert classes == [d.cls for d in want.detections] != []
    np.testing.assert_allclose(
        boxes, [[d.x, d.y, d.z, d.l, d.w, d.h, d.yaw] for d in want.detections], rtol=1e-6,
        atol=1e-5)
    np.testing.assert_allclose(scores, [d.score for d in want.detections], atol=1e-6)
    response = result.get_response()
    assert response["model_name"] == info["name"] and response["model_version"] == info["hash"]


def test_options_are_parameters_and_outputs_can_be_chosen(client, v1, points):
    info, _ = v1
    result = _infer(client, info["name"], points, outputs=("classes",), classes="Car",
                    score_threshold=0.05, max_detections=3)
    classes = result.as_numpy("classes")
    assert 0 < len(classes) <= 3 and set(classes.tolist()) == {b"Car"}
    assert result.as_numpy("boxes") is None
    # A sensor 0.3 m higher sees the road 0.3 m lower; sensor_height says so, and moves its
    # points back into KITTI's frame: the boxes of the original cloud (without it, others).
    lowered = points.copy()
    lowered[:, 2] -= 0.3
    first = _infer(client, info["name"], points, score_threshold=THRESHOLD)
    a, a_classes = first.as_numpy("boxes"), first.as_numpy("classes")
    b = _infer(client, info["name"], lowered, score_threshold=THRESHOLD).as_numpy("boxes")
    c = _infer(client, info["name"], lowered, score_threshold=THRESHOLD,
               sensor_height=1.73 + 0.3).as_numpy("boxes")
    # To the float32 rounding of a move down and back (millimetres), which can also swap two
    # detections of nearly equal score: each box of c is matched to the nearest of a.
    assert len(c) == len(a) > 0
    nearest = np.linalg.norm(c[:, None, :3] - a[None, :, :3], axis=-1).argmin(axis=1)
    assert sorted(nearest.tolist()) == list(range(len(a)))
    # Every box but a pedestrian's to 2 cm: a pedestrian's footprint is near square, and the
    # resampling of a voxel that those millimetres cause can turn its heading by a radian and
    # move it by 2 cm (the stride-4 model); its centre to 5 cm (a missing sensor_height: 0.3 m).
    np.testing.assert_allclose(c[:, :3], a[nearest, :3], atol=0.05)
    shaped = a_classes[nearest] != b"Pedestrian"
    np.testing.assert_allclose(c[shaped], a[nearest][shaped], atol=0.02)
    assert b.shape != a.shape or not np.allclose(b, a, atol=0.1)


def test_the_protocols_errors(client, v1, points, server_url):
    info, _ = v1
    name = info["name"]
    cases = [
        (lambda: _infer(client, "another-model", points), "404", "no model 'another-model'"),
        (lambda: _infer(client, name, points[:, :3].copy()), "400", "shape [120268, 3]"),
        (lambda: _infer(client, name, points, colour="red"), "422", "unknown colour"),
        (lambda: _infer(client, name, points, score_threshold=2), "422", "score_threshold"),
        (lambda: _infer(client, name, points, outputs=("masks",)), "400", "unknown masks"),
    ]
    for call, status, needle in cases:
        with pytest.raises(InferenceServerException) as e:
            call()
        assert e.value.status() == status and needle in e.value.message(), e.value
    tensor = triton.InferInput("points", [2, 4], "FP64")
    tensor.set_data_from_numpy(np.zeros((2, 4)))
    with pytest.raises(InferenceServerException, match="datatype FP64"):
        client.infer(name, [tensor])

    url = f"{server_url}/v2/models/{name}/infer"
    header = json.dumps({"inputs": [{"name": "points", "shape": [2, 4], "datatype": "FP32",
                                     "parameters": {"binary_data_size": 32}}]}).encode()
    raw = [
        (b"{not json", {}, 400, "not an inference request"),
        (header + b"\0" * 31, {"Inference-Header-Content-Length": str(len(header))}, 400,
         "31 follow"),
        (header, {"Inference-Header-Content-Length": str(len(header) + 5)}, 400,
         "not a length within"),
        (json.dumps({"inputs": [{"name": "points", "shape": [2, 4], "datatype": "FP32",
                                 "data": [1, 2, 3]}]}).encode(), {}, 400, "needs 8 values"),
    ]
    for body, headers, status, needle in raw:
        r = httpx.post(url, content=body, headers=headers, timeout=30)
        assert r.status_code == status and needle in r.json()["error"], (r.status_code, r.text)
    # A good request still works afterwards, with JSON data and a binary BYTES output.
    good = json.dumps({"inputs": [{"name": "points", "shape": [1, 4], "datatype": "FP32",
                                   "data": [[10.0, 0.0, -1.0, 0.5]]}],
                       "outputs": [{"name": "classes", "parameters": {"binary_data": True}}]})
    r = httpx.post(url, content=good, timeout=30)
    assert r.status_code == 200
    head_length = int(r.headers["Inference-Header-Content-Length"])
    head = json.loads(r.content[:head_length])
    assert head["outputs"][0]["shape"] == [0] and r.content[head_length:] == b""
