"""Frames for the evaluation's tests, built from label lines."""
from __future__ import annotations

from yolo3d.model.kitti import Labels, parse_labels


def obj(type_="Car", *, x=0.0, z=20.0, y=1.6, bbox=(100.0, 100.0, 200.0, 160.0), occ=0,
        trunc=0.0, alpha=0.0, ry=0.0, dims=(1.5, 1.6, 4.0), score=None) -> str:
    """One label line; a result line when score is given."""
    fields = [type_, repr(float(trunc)), str(occ), repr(float(alpha)),
              *(repr(float(v)) for v in bbox), *(repr(float(v)) for v in dims),
              *(repr(float(v)) for v in (x, y, z, ry))]
    if score is not None:
        fields.append(repr(float(score)))
    return " ".join(fields)


def frame(*lines: str) -> Labels:
    return parse_labels("\n".join(lines))


def dontcare(bbox) -> str:
    return ("DontCare -1 -1 -10 " + " ".join(repr(float(v)) for v in bbox)
            + " -1 -1 -1 -1000 -1000 -1000 -10")


def perfect_frames(n: int, score=0.5):
    """n frames with one easy Car each, detected exactly."""
    return [frame(obj()) for _ in range(n)], [frame(obj(score=score)) for _ in range(n)]
