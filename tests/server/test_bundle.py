"""The bundle loader refuses anything but the exact files the manifest describes."""
from __future__ import annotations

import json
import shutil

import pytest

from yolo3d.server.bundle import DEFAULT_BUNDLE, MANIFEST, BundleError, load_bundle, sha256
from yolo3d.server.pipeline import Pipeline


@pytest.fixture
def copy(tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(DEFAULT_BUNDLE, dst)
    return dst


def _manifest(path):
    return json.loads((path / MANIFEST).read_text())


def _write(path, manifest):
    (path / MANIFEST).write_text(json.dumps(manifest))


def test_shipped_bundle_loads():
    b = load_bundle()
    assert b.path == DEFAULT_BUNDLE and b.preset == "fast"
    assert b.precisions == ("fp32", "fp16")
    assert b.hash == sha256(DEFAULT_BUNDLE / MANIFEST)[:16]
    assert b.graph("fp32", "3dnet").name == "3dnet.onnx"
    assert b.graph("fp32", "3dnet_openvino").name == "3dnet.openvino.onnx"
    assert b.has_graph("fp32", "3dnet_openvino") and not b.has_graph("fp16", "3dnet_openvino")
    assert b.graph("fp32", "vfe").name == "vfe.onnx"
    assert b.graph("fp16", "vfe").name == "vfe.fp16.onnx"
    with pytest.raises(BundleError, match="no bf16"):
        b.graph("bf16", "vfe")


def test_shipped_bundle_is_the_export_of_the_committed_default_checkpoint():
    # The model card describes checkpoints/default_fast; a retrained checkpoint committed
    # without a new export (or the reverse) would make it describe another model.
    manifest = _manifest(DEFAULT_BUNDLE)
    checkpoint = DEFAULT_BUNDLE.parents[2] / "checkpoints" / "default_fast" / "last.pt"
    assert manifest["checkpoint_sha256"] == sha256(checkpoint)
    assert manifest["name"] == "default-fast"
    assert set(manifest["config"]["classes"]) == {"Car", "Pedestrian", "Cyclist"}


@pytest.mark.parametrize("name", ["3dnet.onnx", "3dnet.openvino.onnx"])
def test_a_changed_byte_is_refused(copy, name):
    graph = copy / name
    data = bytearray(graph.read_bytes())
    data[len(data) // 2] ^= 0xFF
    graph.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=rf"{name} does not match its manifest"):
        load_bundle(copy)


def test_a_bundle_without_the_openvino_form_loads(copy):
    # bundles exported before the OpenVINO form existed: every runtime runs 3dnet.onnx
    manifest = _manifest(copy)
    del manifest["graphs"]["fp32"]["3dnet_openvino"]
    _write(copy, manifest)
    (copy / "3dnet.openvino.onnx").unlink()
    assert not load_bundle(copy).has_graph("fp32", "3dnet_openvino")


@pytest.mark.parametrize("damage, message", [
    (lambda p: (p / MANIFEST).unlink(), "has no model.json"),
    (lambda p: (p / MANIFEST).write_text("{not json"), "not readable JSON"),
    (lambda p: (p / MANIFEST).write_bytes(b"\xff\xfe\x00"), "not readable JSON"),
    (lambda p: _write(p, {**_manifest(p), "format": "other-1"}), "format 'other-1'"),
    (lambda p: _write(p, {**_manifest(p), "format": "yolo3d-bundle-1"}),  # its VFE took (N, T, 7)
     r"format 'yolo3d-bundle-1', expected 'yolo3d-bundle-2' \(a bundle of an older yolo3d: "
     r"export its checkpoint again"),
    (lambda p: _write(p, [1, 2]), "format"),
    (lambda p: _write(p, {**_manifest(p), "config": {**_manifest(p)["config"], "bogus": 1}}),
     "config is not valid"),
    (lambda p: _write(p, {**_manifest(p), "config": {**_manifest(p)["config"],
                                                    "voxel_size": [0.3, 0.2, 0.4]}}),
     "config is not valid"),
    (lambda p: (p / "vfe.onnx").unlink(), "vfe graph 'vfe.onnx' is missing"),
    (lambda p: (p / "vfe.fp16.onnx").write_bytes(b"\x08\x07"),
     "vfe.fp16.onnx does not match its manifest"),
    (lambda p: _write(p, {**_manifest(p), "graphs": {}}), "no fp32 graphs"),
    (lambda p: _write(p, {**_manifest(p), "graphs": {"fp32": {"vfe": {"file": "vfe.onnx"}}}}),
     "lacks its vfe graph or its sha256"),
])
def test_damaged_bundles_are_refused(copy, damage, message):
    damage(copy)
    with pytest.raises(BundleError, match=message):
        load_bundle(copy)


def test_files_outside_the_bundle_are_refused(copy, tmp_path):
    outside = tmp_path / "evil.onnx"
    shutil.copy(copy / "vfe.onnx", outside)
    m = _manifest(copy)
    m["graphs"]["fp32"]["vfe"] = {"file": "../evil.onnx", "sha256": sha256(outside)}
    _write(copy, m)
    with pytest.raises(BundleError, match="missing"):
        load_bundle(copy)


def test_not_a_folder(tmp_path):
    with pytest.raises(BundleError, match="not a folder"):
        load_bundle(tmp_path / "nowhere")


def test_a_graph_of_another_config_is_refused_even_with_a_fixed_up_hash(copy):
    """Swap in a graph whose metadata says another config and repair the manifest's hash:
    the loader's hash check passes, the pipeline's metadata check does not."""
    import onnx

    m = onnx.load(str(copy / "vfe.onnx"))
    for prop in m.metadata_props:
        if prop.key == "yolo3d.config":
            cfg = json.loads(prop.value)
            cfg["max_voxels"] = 123
            prop.value = json.dumps(cfg)
    onnx.save(m, str(copy / "vfe.onnx"))
    manifest = _manifest(copy)
    for variant in manifest["graphs"].values():
        if variant["vfe"]["file"] == "vfe.onnx":
            variant["vfe"]["sha256"] = sha256(copy / "vfe.onnx")
    _write(copy, manifest)
    bundle = load_bundle(copy)
    with pytest.raises(BundleError, match="another config"):
        Pipeline(bundle, provider="cpu", precision="fp32")


def test_an_unloadable_graph_is_a_bundle_error(copy):
    (copy / "vfe.onnx").write_bytes(b"not a model")
    manifest = _manifest(copy)
    for variant in manifest["graphs"].values():
        if variant["vfe"]["file"] == "vfe.onnx":
            variant["vfe"]["sha256"] = sha256(copy / "vfe.onnx")
    _write(copy, manifest)
    with pytest.raises(BundleError, match="could not be loaded by onnxruntime"):
        Pipeline(copy, provider="cpu", precision="fp32")


def test_a_graph_of_another_precision_is_refused(copy):
    """The fp16 3DNet copied over the fp32 one, hash fixed up: same config, same role, but its
    precision tag gives it away."""
    shutil.copy(copy / "3dnet.fp16.onnx", copy / "3dnet.onnx")
    manifest = _manifest(copy)
    manifest["graphs"]["fp32"]["3dnet"]["sha256"] = sha256(copy / "3dnet.onnx")
    _write(copy, manifest)
    with pytest.raises(BundleError, match="is a fp16 graph, listed as fp32"):
        Pipeline(load_bundle(copy), provider="cpu", precision="fp32")
    Pipeline(load_bundle(copy), provider="cpu", precision="fp16")  # its own slot still serves
