"""Pictures: rendered frames show boxes in the right colours (the BEV raster and footprints
themselves are tests/test_drawing.py's)."""
from __future__ import annotations

import numpy as np
import pytest

from yolo3d.model import kitti, pictures


def _colour_pixels(png, rgb, tol=0.12):
    import matplotlib.pyplot as plt

    img = plt.imread(png)[..., :3]
    return int((np.abs(img - np.array(rgb)).max(axis=-1) < tol).sum())


GREEN = (0x2E / 255, 0xCC / 255, 0x40 / 255)
RED = (1.0, 0x2D / 255, 0x2D / 255)


def test_render_real_frame_with_predictions(kitti_root, tmp_path):
    # Predictions: the labelled objects, shifted 2 m sideways, as a result file.
    labels = kitti.read_labels(kitti.FramePaths(kitti_root, "000001").label)
    pred = labels[labels.type != "DontCare"]
    pred.location = pred.location + np.array([2.0, 0.0, 0.0])
    pred.score = np.full(len(pred), 0.9)
    (tmp_path / "pred").mkdir()
    kitti.write_labels(tmp_path / "pred" / "000001.txt", pred)

    bev, cam = pictures.render_frame(kitti_root, "000001", tmp_path / "f.png",
                                     predictions=tmp_path / "pred")
    assert bev == tmp_path / "f.png" and cam == tmp_path / "f_camera.png"
    assert kitti.png_size(bev)[0] > 600 and kitti.png_size(cam)[0] > 1000
    assert _colour_pixels(bev, GREEN) > 50 and _colour_pixels(bev, RED) > 50
    assert _colour_pixels(cam, GREEN) > 50 and _colour_pixels(cam, RED) > 50

    only_gt = pictures.render_frame(kitti_root, "000001", tmp_path / "g.png", camera=False)
    assert only_gt == [tmp_path / "g.png"]
    assert _colour_pixels(only_gt[0], RED) == 0 and _colour_pixels(only_gt[0], GREEN) > 50


def test_render_missing_frame(kitti_root, tmp_path):
    with pytest.raises(FileNotFoundError, match="999999"):
        pictures.render_frame(kitti_root, "999999", tmp_path / "x.png")
