"""The client's own response models describe what a real server publishes in its OpenAPI
schema: the same models, fields, aliases, types and required fields."""
from __future__ import annotations

import httpx
import pytest

from yolo3d.client import models

MODELS = ("DetectResponse", "Detection", "CameraBox", "PointCounts", "Timings", "ModelRef",
          "InputInfo")


def _signature(prop: dict) -> str:
    """A JSON-schema property -> a comparable type string ('number', 'array[number]',
    'Detection', 'Detection|null', ...), independent of titles, descriptions and bounds."""
    if "$ref" in prop:
        return prop["$ref"].rsplit("/", 1)[-1]
    if "anyOf" in prop:
        return "|".join(sorted(_signature(p) for p in prop["anyOf"]))
    if prop.get("type") == "array":
        return f"array[{_signature(prop['items'])}]"
    return prop["type"]


def _shape(schema: dict) -> dict:
    return {"properties": {k: _signature(v) for k, v in schema["properties"].items()},
            "required": sorted(schema.get("required", []))}


@pytest.fixture(scope="module")
def published(server_url):
    return httpx.get(f"{server_url}/openapi.json", timeout=10).json()["components"]["schemas"]


@pytest.mark.parametrize("name", MODELS)
def test_client_model_matches_the_servers_schema(published, name):
    ours = models.DetectResponse.model_json_schema(by_alias=True, mode="serialization")
    ours = {**ours.get("$defs", {}), "DetectResponse": ours}
    assert _shape(ours[name]) == _shape(published[name])


def test_the_detect_answer_is_documented_as_detectresponse(published, server_url):
    spec = httpx.get(f"{server_url}/openapi.json", timeout=10).json()
    ok = spec["paths"]["/v1/detect"]["post"]["responses"]["200"]["content"]["application/json"]
    assert ok["schema"]["$ref"].endswith("/DetectResponse")


def test_the_check_notices_a_difference(published):
    """The comparison is not vacuous: a field renamed or retyped is caught."""
    class Renamed(models.PointCounts):
        extra: int

    assert _shape(Renamed.model_json_schema()) != _shape(published["PointCounts"])
    bad = dict(published["Timings"], properties={**published["Timings"]["properties"],
                                                 "total": {"type": "string"}})
    assert _shape(bad) != _shape(published["Timings"])
