"""Pictures: the BEV raster is placed right, and rendered frames show boxes in the right colours."""
from __future__ import annotations

import numpy as np
import pytest

from yolo3d.model import kitti, pictures


def test_bev_raster_places_points_and_keeps_the_highest():
    pts = np.array([[10.05, 0.05, -1.0], [10.05, 0.05, 0.0], [0.05, 39.95, -3.0],
                    [np.nan, 0.0, 0.0], [80.0, 0.0, 0.0]])
    img = pictures.bev_raster(pts, (0.0, 70.4), (-40.0, 40.0), (-3.0, 1.0))
    assert img.shape == (704, 800)
    row, col = int((70.4 - 10.05) / 0.1), int((40.0 - 0.05) / 0.1)
    assert img[row, col] == pytest.approx(0.75)  # z = 0 over [-3, 1], the higher of the two
    assert img[703, 0] == pytest.approx(0.0)     # near (x small) is the bottom row, left is +y
    assert np.isfinite(img).sum() == 2           # NaN and out-of-range points are dropped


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
