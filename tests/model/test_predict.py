"""model/predict.py: the PyTorch model's detections, and `yolo3d predict --checkpoint`."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.conftest import REPO, SAMPLE_IDS
from yolo3d.cli import main
from yolo3d.model import geometry, kitti
from yolo3d.model.checkpoint import model_from_checkpoint
from yolo3d.model.coding import make_anchors
from yolo3d.model.predict import checkpoint_detector, predict_points, resolve_device
from yolo3d.model.results import detections_to_labels

CHECKPOINT = REPO / "checkpoints" / "fast_synth_1h.pt"
THRESHOLD = 0.2


def test_checkpoint_detector_is_the_model_of_the_checkpoint(kitti_root):
    detect, config = checkpoint_detector(CHECKPOINT, "cpu", THRESHOLD)
    model, want_config, _ = model_from_checkpoint(CHECKPOINT, torch.device("cpu"))
    model.eval()
    assert config == want_config
    points = kitti.read_velodyne(kitti.FramePaths(kitti_root, SAMPLE_IDS[0]).velodyne)
    got = detect(points)
    want = predict_points(model, points, make_anchors(config), config, torch.device("cpu"),
                          THRESHOLD)
    assert len(want) > 0
    np.testing.assert_array_equal(got.boxes, want.boxes)
    np.testing.assert_array_equal(got.scores, want.scores)
    # Without a threshold, the config's (lower) one: the same boxes, and fainter ones besides.
    default_detect, config = checkpoint_detector(CHECKPOINT, "cpu")
    assert config.eval_score_threshold < THRESHOLD
    default = default_detect(points)
    assert len(default) > len(want) and default.scores.min() >= config.eval_score_threshold
    np.testing.assert_array_equal(default.scores[default.scores >= THRESHOLD], want.scores)

def test_predict_command_with_a_checkpoint_sees_the_cameras_view(tmp_path, kitti_root):
    """As training validates: the points outside camera 2's view are cut before detecting."""
    split = tmp_path / "three.txt"
    split.write_text("\n".join(SAMPLE_IDS) + "\n")
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(CHECKPOINT), "--data", str(kitti_root),
                 "--split", str(split), "--out", str(out), "--device", "cpu",
                 "--score-threshold", str(THRESHOLD)]) == 0
    assert sorted(p.stem for p in out.glob("*.txt")) == list(SAMPLE_IDS)
    detect, config = checkpoint_detector(CHECKPOINT, "cpu", THRESHOLD)
    assert config.train.crop_to_fov
    for fid in SAMPLE_IDS:
        paths = kitti.FramePaths(kitti_root, fid)
        points, calib = kitti.read_velodyne(paths.velodyne), kitti.read_calib(paths.calib)
        size = paths.image_size()
        want = detections_to_labels(detect(points[geometry.in_camera_fov(points, calib, size)]),
                                    config, calib, size)
        written = kitti.read_labels(out / f"{fid}.txt")
        assert len(written) == len(want)
        np.testing.assert_allclose(written.location, want.location, atol=0.01)
        np.testing.assert_allclose(written.score, want.score, atol=1e-4)


def test_a_device_this_machine_lacks_is_one_clear_error():
    with pytest.raises(ValueError, match="not a device"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")
    assert resolve_device("cpu") == torch.device("cpu")
