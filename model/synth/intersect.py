"""Where rays from the sensor meet each kind of primitive: oriented boxes, capped vertical
cylinders, oriented ellipsoids and the ground's height field (NumPy only).

The rays leave the origin (the sensor) along unit directions d. Each function is vectorised
over all its (primitive, ray) pairs, P of them, and returns (keep (P,) bool: the ray meets the
primitive, t (P,): the distance along the ray of the first crossing, cos_incidence (P,): |cos|
of the angle between the ray and the surface normal there), which `sensor.cast` turns into
returns.
"""
from __future__ import annotations

import numpy as np

from yolo3d.model.synth.scene import Ground


def hit_boxes(d, centre, half, rot):
    """d (P, 3) unit rays; centre, half (P, 3); rot (P, 3, 3) -> (keep, t, cos) (P,) each."""
    o = -np.einsum("pij,pi->pj", rot, centre)  # the sensor in box coordinates
    dl = np.einsum("pij,pi->pj", rot, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    tnear = np.minimum(t1, t2)
    tfar = np.maximum(t1, t2)
    axis = np.argmax(tnear, axis=1)
    t_in = np.take_along_axis(tnear, axis[:, None], 1)[:, 0]
    t_out = tfar.min(axis=1)
    keep = (t_out >= t_in) & (t_out > 1e-6)
    t = np.where(t_in > 1e-6, t_in, t_out)
    cos = np.abs(np.take_along_axis(dl, axis[:, None], 1)[:, 0])
    return keep, t, cos


def hit_cylinders(d, centre, z, radius):
    """d (P, 3); centre (P, 2) xy; z (P, 2) bottom, top; radius (P,). Vertical axis, capped.
    -> (keep, t, cos) (P,) each."""
    ox, oy = -centre[:, 0], -centre[:, 1]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = np.maximum(dx * dx + dy * dy, 1e-12)
    b = 2 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    t_side = (-b - sq) / (2 * a)
    z_side = t_side * dz
    side = (disc >= 0) & (t_side > 1e-6) & (z_side >= z[:, 0]) & (z_side <= z[:, 1])
    # Caps: a ray entering through the top (going down) or the bottom (going up).
    with np.errstate(divide="ignore", invalid="ignore"):
        plane = np.where(dz < 0, z[:, 1], z[:, 0])
        t_cap = plane / np.where(np.abs(dz) < 1e-12, 1e-12, dz)
    px, py = ox + t_cap * dx, oy + t_cap * dy
    cap = (~side) & (t_cap > 1e-6) & (px * px + py * py <= radius * radius)
    t = np.where(side, t_side, t_cap)
    nx = (ox + t_side * dx) / np.maximum(radius, 1e-9)
    ny = (oy + t_side * dy) / np.maximum(radius, 1e-9)
    cos = np.where(side, np.abs(nx * dx + ny * dy), np.abs(dz))
    return side | cap, t, cos


def hit_ellipsoids(d, centre, semi, rot):
    """d (P, 3); centre, semi (P, 3); rot (P, 3, 3) -> (keep, t, cos) (P,) each."""
    o = -np.einsum("pij,pi->pj", rot, centre) / semi
    dl = np.einsum("pij,pi->pj", rot, d) / semi
    a = np.einsum("pj,pj->p", dl, dl)
    b = 2 * np.einsum("pj,pj->p", o, dl)
    c = np.einsum("pj,pj->p", o, o) - 1
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    t0 = (-b - sq) / (2 * a)
    t1 = (-b + sq) / (2 * a)
    t = np.where(t0 > 1e-6, t0, t1)
    keep = (disc >= 0) & (t > 1e-6)
    p = o + t[:, None] * dl  # on the unit sphere, in scaled coordinates
    n_local = p / semi  # gradient of the implicit surface in box-aligned coordinates
    n = np.einsum("pij,pj->pi", rot, n_local)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cos = np.abs(np.einsum("pj,pj->p", n, d))
    return keep, t, cos


def _first_root(qa, qb, qc, lo, hi):
    """The smallest root t of qa t^2 + qb t + qc = 0 with max(lo, 0) < t <= hi, else inf; all (R,)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        disc = qb * qb - 4 * qa * qc
        sq = np.sqrt(np.maximum(disc, 0))
        q = -0.5 * (qb + np.where(qb >= 0, sq, -sq))  # the cancellation-free pair of roots
        linear = np.abs(qa) < 1e-12
        r1 = np.where(linear, -qc / qb, q / qa)
        r2 = np.where(linear, np.inf, qc / q)
    best = np.full(qa.shape, np.inf)
    for r in (r1, r2):
        ok = (disc >= 0) & np.isfinite(r) & (r > np.maximum(lo, 0)) & (r <= hi)
        best = np.where(ok & (r < best), r, best)
    return best


def hit_ground(d, ground: Ground, max_range: float):
    """d (R, 3) -> (keep, t, cos) (R,) against the height field."""
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    rho2 = dx * dx + dy * dy
    # Without the waves, the height along a ray is quadratic in t on each piece of the hill
    # (before, on and after its curve), so every piece is solved exactly; qa t^2 + qb t + qc = 0.
    qa = ground.curvature * rho2
    qb = ground.slope[0] * dx + ground.slope[1] * dy - dz
    qc = np.full_like(dx, -ground.h0)
    if not ground.hill_grade:
        t = _first_root(qa, qb, qc, 0.0, np.inf)
    else:
        u = ground.hill_along[0] * dx + ground.hill_along[1] * dy  # ds/dt
        s0, length, grade = ground.hill_start, ground.hill_length, ground.hill_grade
        with np.errstate(divide="ignore"):
            inv_u = np.where(u > 1e-9, 1.0 / u, np.inf)  # a ray going backwards never climbs it
        t0 = np.where(u > 1e-9, s0 * inv_u, np.inf)
        t1 = np.where(u > 1e-9, (s0 + length) * inv_u, np.inf)
        k = grade / (2 * length)
        before = _first_root(qa, qb, qc, 0.0, t0)
        curve = _first_root(qa + k * u * u, qb - 2 * k * u * s0, qc + k * s0 * s0, t0, t1)
        after = _first_root(qa, qb + grade * u, qc - grade * (s0 + length / 2), t1, np.inf)
        t = np.where(np.isfinite(before), before, np.where(np.isfinite(curve), curve, after))
    # The small undulations: Newton steps on f(t) = t dz - z_g(t d), clipped, from the solve above.
    ok = np.isfinite(t) & (t < 1.5 * max_range)
    if ground.waves and ok.any():
        tt = t[ok]
        ddx, ddy, ddz = dx[ok], dy[ok], dz[ok]
        for _ in range(3):
            x, y = tt * ddx, tt * ddy
            f = tt * ddz - ground.height(x, y)
            gx, gy = ground.gradient(x, y)
            fp = ddz - gx * ddx - gy * ddy
            step = np.where(fp < -1e-6, -f / np.where(fp < -1e-6, fp, -1.0), 0.0)
            tt = tt + np.clip(step, -0.1 * tt, 0.1 * tt)
        t[ok] = tt
    keep = np.isfinite(t) & (t <= max_range) & (t > 0)
    t_kept = np.where(keep, t, 0.0)
    x, y = t_kept * dx, t_kept * dy
    gx, gy = ground.gradient(x, y)
    nrm = np.sqrt(gx * gx + gy * gy + 1)
    cos = np.abs(-gx * dx - gy * dy + dz) / nrm
    return keep, t, cos
