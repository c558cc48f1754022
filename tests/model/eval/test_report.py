"""model/eval/report.py: the devkit's text table and the precision-recall pictures."""
from __future__ import annotations

from tests.model.eval.frames import frame, obj, perfect_frames
from yolo3d.model.eval.evaluation import CLASSES, evaluate_labels
from yolo3d.model.eval.report import format_table, plot_pr_curves


def test_format_table_and_plots(tmp_path):
    gt, dt = perfect_frames(80)
    dt[0] = frame(obj(score=0.5), obj(x=10.0, bbox=(600, 100, 700, 160), score=0.9))
    r = evaluate_labels(gt, dt, classes=("Car", "Pedestrian"))
    text = format_table(r)
    assert "Car AP@0.70, 0.70, 0.70" in text and "Car AP_R40@0.70, 0.50, 0.50" in text
    assert "3d   AP:98.7654, 98.7654, 98.7654" in text
    assert "n/a" in text  # Pedestrian has no detections
    paths = plot_pr_curves(r, tmp_path / "plots")
    assert [p.name for p in paths] == ["pr_car_strict.png", "pr_car_loose.png",
                                       "pr_pedestrian_strict.png", "pr_pedestrian_loose.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_not_evaluated_reads_n_a():
    """A class without detections is "n/a" in the table, not 0: the devkit did not evaluate it."""
    gt, _ = perfect_frames(5)
    text = format_table(evaluate_labels(gt, [frame() for _ in gt]))
    for cls in CLASSES:
        assert f"{cls} AP@" in text
    assert "0.0000" not in text and "n/a" in text
