"""One synthetic frame: a sampled street, its scan, a KITTI-like calib and the KITTI labels of
every object that camera 2 sees and the sensor hit (NumPy only).

Labels: 2D box and truncation from the projection of each 3D box, occlusion from the share of
its rays that reached it, DontCare for those too small or far. Everything is a function of
(seed, frame index): frame i is the same whatever the number of workers, because its generator
is seeded from `SeedSequence(seed, spawn_key=(0, i))`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from yolo3d.model import geometry, kitti
from yolo3d.model.synth.scene import Ground
from yolo3d.model.synth.sensor import SENSOR, Sensor, cast
from yolo3d.model.synth.street import build_scene

LABEL_MIN_HEIGHT_PX = 15.0  # below this an object becomes a DontCare region (KITTI ~20-25 px)
LABEL_MAX_DISTANCE = 80.0  # m; beyond it too (KITTI's annotators stopped about here)
LABEL_MIN_POINTS = 3  # an object needs this many points in its box to be labelled
DONTCARE_MIN_HEIGHT_PX = 4.0
# Occlusion level from the visible share v of an object's rays: v >= 0.8 -> 0, >= 0.4 -> 1, else 2.
OCCLUSION_VISIBLE = (0.8, 0.4)


# ---- calibration -------------------------------------------------------------------------------

def make_calib(rng: np.random.Generator) -> kitti.Calib:
    """A KITTI-like calib with small per-frame perturbations: a 0.54 m stereo rig, camera 2 6 cm
    left of camera 0, LiDAR about 27 cm behind and 8 cm above the cameras, axes x-fwd/y-left/z-up
    swapped to camera x-right/y-down/z-fwd."""
    f = float(rng.choice([707.05, 721.54])) * (1 + rng.normal(0, 0.002))
    cx, cy = 607.0 + rng.normal(0, 3.0), 176.0 + rng.normal(0, 4.0)
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])

    def proj(t):
        return k @ np.c_[np.eye(3), np.asarray(t, float)]

    p0 = proj([0, 0, 0])
    p1 = proj([-0.537, 0, 0])
    p2 = proj([0.060 + rng.normal(0, 0.002), -0.0003 + rng.normal(0, 0.0003), 0.0027])
    p3 = proj([-0.473 + rng.normal(0, 0.002), 0.003, 0.0035])
    r0 = _small_rotation(rng, 0.5)
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    r_vc = _small_rotation(rng, 0.3) @ axes
    t_vc = np.array([-0.006, -0.07, -0.29]) + rng.normal(0, [0.01, 0.008, 0.02])
    tr_vc = np.c_[r_vc, t_vc]
    tr_iv = np.c_[_small_rotation(rng, 0.5), [-0.81, 0.32, -0.80] + rng.normal(0, 0.005, 3)]
    return kitti.Calib(P0=p0, P1=p1, P2=p2, P3=p3, R0_rect=r0, Tr_velo_to_cam=tr_vc,
                       Tr_imu_to_velo=tr_iv)


def _small_rotation(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    """(3, 3) rotation by normally distributed angles (sigma in degrees) about x, y, z."""
    ax, ay, az = np.radians(rng.normal(0, sigma_deg, 3))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


# ---- one frame ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class SynthFrame:
    """One synthetic frame.

    points (N, 4) float32 x, y, z, reflectance (LiDAR frame); ring (N,) int beam index (0 top);
    point_object (N,) int object index, or -1 (scene.BACKGROUND), -4 (scene.FURNITURE);
    labels: kitti.Labels (camera frame, KITTI lines, labelled objects first, then DontCare); calib: kitti.Calib; boxes (K, 7) LiDAR boxes of every
    object in the scene; classes (K,) str; object_points (K,) points inside each object's own
    box; visible_share (K,) share of the object's rays that reached it (NaN when none met it);
    label_object (L,) the object index behind each label line; scene_type str;
    ground: the frame's scene.Ground (objects stand on it)."""

    points: np.ndarray
    ring: np.ndarray
    point_object: np.ndarray
    labels: kitti.Labels
    calib: kitti.Calib
    boxes: np.ndarray
    classes: np.ndarray
    object_points: np.ndarray
    visible_share: np.ndarray
    label_object: np.ndarray
    scene_type: str
    ground: Ground

    @property
    def label_boxes(self) -> np.ndarray:
        """(L', 7) LiDAR boxes of the labelled (non-DontCare) lines, in label order."""
        keep = self.labels.type != "DontCare"
        return self.boxes[self.label_object[keep]] if keep.any() else np.zeros((0, 7))


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame `index`: independent of any other frame and of the worker count."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(0, int(index))))


def furniture_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame `index`'s street furniture: independent of `frame_rng`'s stream."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(1, int(index))))


def occlusion_level(visible_share: np.ndarray) -> np.ndarray:
    """visible_share (K,) in [0, 1] or NaN -> KITTI occluded (K,): 0 / 1 / 2, 3 when unknown."""
    v = np.asarray(visible_share, dtype=np.float64)
    full, part = OCCLUSION_VISIBLE
    out = np.where(v >= full, 0, np.where(v >= part, 1, 2))
    return np.where(np.isnan(v), 3, out).astype(np.int64)


def make_labels(boxes: np.ndarray, classes: np.ndarray, object_points: np.ndarray,
                visible_share: np.ndarray, calib: kitti.Calib,
                image_size: tuple[int, int] = kitti.DEFAULT_IMAGE_SIZE):
    """Objects -> (kitti.Labels, label_object (L,)).

    boxes (K, 7) LiDAR; classes (K,); object_points (K,) points in each box; visible_share (K,).
    An object gets a line when its 3D box projects into image 2 and the sensor put points in it:
    its class when it is at least LABEL_MIN_HEIGHT_PX tall, within LABEL_MAX_DISTANCE and holds
    LABEL_MIN_POINTS points, else DontCare (if at least DONTCARE_MIN_HEIGHT_PX tall)."""
    if len(boxes) == 0:
        return kitti.Labels(), np.zeros(0, np.int64)
    loc, dims, ry = geometry.lidar_to_camera_boxes(boxes, calib)
    corners = geometry.camera_box_corners(loc, dims, ry)
    bbox, trunc, visible = geometry.project_boxes_to_image(corners, calib, image_size)
    alpha = geometry.alpha_from_rotation_y(ry, loc)
    height_px = bbox[:, 3] - bbox[:, 1]
    dist = np.hypot(boxes[:, 0], boxes[:, 1])
    seen = visible & (object_points > 0)
    labelled = (seen & (height_px >= LABEL_MIN_HEIGHT_PX) & (dist <= LABEL_MAX_DISTANCE)
                & (object_points >= LABEL_MIN_POINTS))
    dontcare = seen & ~labelled & (height_px >= DONTCARE_MIN_HEIGHT_PX)
    lab = np.flatnonzero(labelled)
    lab = lab[np.argsort(loc[lab, 2], kind="stable")]
    dc = np.flatnonzero(dontcare)
    dc = dc[np.argsort(loc[dc, 2], kind="stable")]
    occ = occlusion_level(visible_share)
    n_l, n_d = len(lab), len(dc)
    labels = kitti.Labels(
        type=np.array(list(classes[lab]) + ["DontCare"] * n_d, dtype=object),
        truncated=np.r_[trunc[lab], np.full(n_d, -1.0)],
        occluded=np.r_[occ[lab], np.full(n_d, -1)].astype(np.int64),
        alpha=np.r_[alpha[lab], np.full(n_d, -10.0)],
        bbox=np.r_[bbox[lab], bbox[dc]].reshape(-1, 4),
        dimensions=np.r_[dims[lab], np.full((n_d, 3), -1.0)].reshape(-1, 3),
        location=np.r_[loc[lab], np.full((n_d, 3), -1000.0)].reshape(-1, 3),
        rotation_y=np.r_[ry[lab], np.full(n_d, -10.0)],
        score=np.full(n_l + n_d, np.nan),
    )
    return labels, np.r_[lab, dc].astype(np.int64)


def generate_frame(seed: int, index: int, sensor: Sensor = SENSOR,
                   furniture: bool = False) -> SynthFrame:
    """Frame `index` of the data set of `seed`: a sampled street, its scan, calib and labels;
    furniture: street furniture as well (bicycle racks, bins, walls...: unlabelled clutter)."""
    rng = frame_rng(seed, index)
    # One generator, drawn from in this order (street, calib, scan): a frame's bytes depend on it.
    # The furniture has its own, so with it the frame is the same street, calib and traffic.
    scene, boxes, classes, kind = build_scene(
        rng, furniture=furniture_rng(seed, index) if furniture else None)
    calib = make_calib(rng)
    scan = cast(scene, sensor, rng)
    k = len(boxes)
    object_points = np.zeros(k, np.int64)
    if k:
        order = np.argsort(scan.obj, kind="stable")
        starts = np.searchsorted(scan.obj[order], np.arange(k + 1))
        for j in range(k):
            idx = order[starts[j]:starts[j + 1]]
            if len(idx):
                object_points[j] = int(geometry.points_in_boxes(scan.points[idx], boxes[j:j + 1]).sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(scan.rays_total > 0, scan.rays_visible / np.maximum(scan.rays_total, 1), np.nan)
    labels, label_object = make_labels(boxes, classes, object_points, share, calib)
    return SynthFrame(points=scan.points, ring=scan.ring.astype(np.int64), point_object=scan.obj,
                      labels=labels, calib=calib, boxes=boxes, classes=classes,
                      object_points=object_points, visible_share=share,
                      label_object=label_object, scene_type=kind, ground=scene.ground)
