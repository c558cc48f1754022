"""Training: it learns, it resumes exactly, checkpoints load safely, two ranks stay in step."""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import REPO, SAMPLE_IDS
from yolo3d.model import kitti
from yolo3d.model.checkpoint import load_checkpoint, model_from_checkpoint
from yolo3d.model.config import get_config
from yolo3d.model.networks import Yolo3D
from yolo3d.model.synth.dataset import generate_dataset
from yolo3d.model.train import loop as train_module
from yolo3d.model.train.dataset import KittiDataset, collate
from yolo3d.model.train.frames import load_frame
from yolo3d.model.train.gt_database import build_database
from yolo3d.model.train.loop import cpu_has_native_bf16, forward_dtype, lr_at, train
from yolo3d.model.train.options import RunOptions


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    """Four synthetic frames; val lists the same frames as train (for overfitting)."""
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, frames=4, seed=7, workers=2, val_fraction=0.0, progress=False)
    kitti.write_image_set(root / "ImageSets" / "val.txt",
                          kitti.read_image_set(root / "ImageSets" / "train.txt"))
    return root


def small_config(epochs: int, lr: float = 5e-3, augment: bool = False):
    """The fast preset on a 35 x 38 m patch: the same network, a quarter of the cells."""
    cfg = get_config("fast", x_range=(0.0, 35.2), y_range=(-19.2, 19.2), max_voxels=12000)
    t = dataclasses.replace(cfg.train, epochs=epochs, batch_size=2, lr=lr, workers=0,
                            val_every=1000, warmup_fraction=0.05)
    if not augment:
        t = dataclasses.replace(t, flip_probability=0.0, rotation=0.0, scale=(1.0, 1.0),
                                object_shift=0.0, object_rotation=0.0)
    return cfg.replace(train=t)


@pytest.fixture
def deterministic_two_threads():
    """torch's deterministic algorithms on 2 threads, whatever the machine has: the overfit run
    is then the same, bit for bit, every time in one environment (and the bound below is taken
    from its spread across environments)."""
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(2)
    torch.use_deterministic_algorithms(True)
    yield
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(deterministic)


def test_it_learns_to_detect_the_cars_it_saw(tiny_data, tmp_path, deterministic_two_threads):
    row = train(small_config(epochs=100), RunOptions(data=tiny_data, out=tmp_path, progress=False))
    assert row["precision"] == "float32"
    # R40 with n counting ground truths tops out at (n - 1) / 40 (the devkit keeps one precision
    # sample per true positive): these frames hold 22 moderate cars, so 52.5 is perfect.
    # Training is chaotic: the order of float sums (threads, the CPU's kernels) moves the end
    # point. AP_BEV / final loss measured (docs/testing.md, "The overfit test"): the lock on a
    # 2-core AVX2 EPYC, 2 threads 32.8 / 2.41 (this test's setting); 1 thread 37.5 / 2.29;
    # oneDNN capped at SSE4.1 39.9 / 2.61; ATen's scalar kernels 37.5 / 2.07; MKL's compatible
    # path 37.5 / 2.24; 1 thread, SSE4.1 and scalar kernels 37.5 / 1.69; numpy 2.2.6 in place of
    # the lock's 2.4.6 32.8 / 2.41 (the same bits); an AMX Xeon before the lock 38.3 / 3.14.
    # Untrained: 0. Trained on a broken target (x and y swapped in the box targets): 3.9, with a
    # loss of 2.50, so the loss alone cannot tell. 20 is 12.8 points (5 cars) below the lowest.
    assert row["bev_R40_moderate"] >= 20.0, row
    assert row["total"] < 4.0
    history = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    # The first epoch's loss is above 99 everywhere measured: 40x the last.
    assert len(history) == 100 and float(history[0]["total"]) > 20 * float(history[-1]["total"])
    assert (tmp_path / "loss.png").stat().st_size > 5000 and (tmp_path / "best.pt").exists()


def test_mixed_precision_trains(tiny_data, tmp_path, deterministic_two_threads):
    """bfloat16 autocast on a CPU learns: 10 epochs of the overfit run. The full 100 (AP_BEV
    37.5 here, 39.4 on AMX; docs/training.md) take 460 s on a CPU that emulates bfloat16, too
    long for the suite; which layers stay float32 is tested in test_networks."""
    cfg = small_config(epochs=10)
    cfg = cfg.replace(train=dataclasses.replace(cfg.train, precision="mixed"))
    row = train(cfg, RunOptions(data=tiny_data, out=tmp_path, progress=False))
    assert row["precision"] == "bfloat16"
    history = [float(r["total"]) for r in csv.DictReader(open(tmp_path / "metrics.csv"))]
    # 99.2 -> 12.8 here (fp32 on the same 10 epochs: 99.6 -> 11.4).
    assert len(history) == 10 and all(map(math.isfinite, history))
    assert history[-1] < 25.0 and history[0] > 4 * history[-1]


def test_resume_continues_exactly(tiny_data, tmp_path):
    cfg = small_config(epochs=2, augment=True)
    straight = train(cfg, RunOptions(data=tiny_data, out=tmp_path / "a", progress=False,
                                     steps_per_epoch=2, max_val_frames=1))
    train(cfg, RunOptions(data=tiny_data, out=tmp_path / "b", progress=False, steps_per_epoch=2,
                          max_val_frames=1, stop_after=1))
    assert load_checkpoint(tmp_path / "b" / "last.pt")["epoch"] == 1
    # A run killed inside epoch 2 has logged steps its checkpoint never saw.
    with open(tmp_path / "b" / "steps.csv") as f:
        lines = f.readlines()
    with open(tmp_path / "b" / "steps.csv", "a") as f:
        f.write(lines[-1].replace("1,2,", "2,3,", 1))
    resumed = train(cfg, RunOptions(data=tiny_data, out=tmp_path / "b", progress=False,
                                    steps_per_epoch=2, max_val_frames=1, resume=True))
    a = load_checkpoint(tmp_path / "a" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["epoch"] == b["epoch"] == 2 and a["step"] == b["step"] == 4
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert straight["total"] == resumed["total"]
    logged = [[r["epoch"], r["step"], r["total"]] for r in csv.DictReader(open(tmp_path / "b" / "steps.csv"))]
    assert logged == [[r["epoch"], r["step"], r["total"]]
                      for r in csv.DictReader(open(tmp_path / "a" / "steps.csv"))]


def test_the_loss_curve_is_drawn_at_most_every_plot_interval_and_after_the_last_epoch(
        tiny_data, tmp_path, monkeypatch):
    drawn = []
    plot = train_module.plot_losses
    monkeypatch.setattr(train_module, "plot_losses",
                        lambda steps, out: (drawn.append(sum(1 for _ in open(steps)) - 1),
                                            plot(steps, out)))
    monkeypatch.setattr(train_module, "PLOT_EVERY_S", 3600.0)
    train(small_config(epochs=3), RunOptions(data=tiny_data, out=tmp_path, progress=False,
                                             steps_per_epoch=1, max_val_frames=1))
    # After the first epoch (nothing drawn yet) and after the last; not between.
    assert drawn == [1, 3] and (tmp_path / "loss.png").stat().st_size > 5000


def test_the_cuda_recipe_float16_with_loss_scaling_resumes_exactly(tiny_data, tmp_path,
                                                                   monkeypatch):
    """What `mixed` does on CUDA (float16 autocast and an enabled gradient scaler), run on the
    CPU, which autocasts float16 too: no GPU has been lent to test it on. The scaler's state is
    saved and resumed with the run, so 1 epoch + resume + 1 epoch equals 2 epochs bit for bit."""
    monkeypatch.setattr(train_module, "forward_dtype", lambda precision, device: torch.float16)
    # The CPU emulates float16 convolutions slowly: a 12.8 m patch (64 x 64 cells) is enough.
    small = small_config(epochs=2, augment=True)
    cfg = get_config("fast", x_range=(0.0, 12.8), y_range=(-6.4, 6.4), max_voxels=4000,
                     train=small.train)
    opts = dict(progress=False, steps_per_epoch=2, max_val_frames=1)
    straight = train(cfg, RunOptions(data=tiny_data, out=tmp_path / "a", **opts))
    train(cfg, RunOptions(data=tiny_data, out=tmp_path / "b", stop_after=1, **opts))
    resumed = train(cfg, RunOptions(data=tiny_data, out=tmp_path / "b", resume=True, **opts))
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert straight["precision"] == resumed["precision"] == "float16"
    assert np.isfinite(straight["total"]) and straight["total"] == resumed["total"]
    # The scaler ran: a power-of-two scale, saved beside the optimiser.
    scale = a["scaler"]["scale"]
    assert scale > 1 and math.log2(scale) == int(math.log2(scale)) and a["scaler"] == b["scaler"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k


def test_precision_choice_and_a_resume_that_changes_it(tiny_data, tmp_path, capsys):
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert forward_dtype("auto", cpu) is None and forward_dtype("fp32", cuda) is None
    assert forward_dtype("mixed", cpu) == torch.bfloat16
    assert forward_dtype("auto", cuda) == forward_dtype("mixed", cuda) == torch.float16
    with pytest.raises(ValueError, match="train.precision must be one of auto, fp32, mixed"):
        get_config("fast").replace(train=dataclasses.replace(get_config("fast").train,
                                                             precision="fp16"))
    # A run started in fp32 on a CPU continues in mixed precision when told so on resume.
    opts = dict(data=tiny_data, out=tmp_path, steps_per_epoch=1, max_val_frames=1)
    train(small_config(epochs=1), RunOptions(**opts))
    # fp32 by default on a CPU; where bfloat16 is native, the run says how to go faster.
    assert ("--precision mixed trains" in capsys.readouterr().err) == cpu_has_native_bf16()
    opts["progress"] = False
    train(small_config(epochs=1), RunOptions(**opts, resume=True,
                                             extra={"epochs": 2, "precision": "mixed"}))
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert [r["precision"] for r in rows] == ["float32", "bfloat16"]
    assert load_checkpoint(tmp_path / "last.pt")["config"]["train"]["precision"] == "mixed"


def test_checkpoint_loads_weights_only_and_refuses_others(tiny_data, tmp_path):
    train(small_config(epochs=1), RunOptions(data=tiny_data, out=tmp_path, progress=False,
                                             steps_per_epoch=1, max_val_frames=1))
    state = torch.load(tmp_path / "last.pt", weights_only=True)
    assert state["config"]["preset"] == "fast" and state["epoch"] == 1
    model, cfg, _ = model_from_checkpoint(tmp_path / "last.pt")
    assert cfg.x_range == (0.0, 35.2) and not model.training
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable yolo3d checkpoint"):
        load_checkpoint(bad)
    torch.save({"weights": torch.zeros(2)}, bad)
    with pytest.raises(ValueError, match="not a yolo3d checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "none.pt")


def test_two_data_sets_mixed_validated_on_both_and_fine_tuned(tiny_data, kitti_root, tmp_path):
    """--data twice with --mix, --val-data twice (the second's columns named after it), and
    --init: the weights of another run, with a fresh optimiser and schedule."""
    real_split = tmp_path / "real.txt"
    kitti.write_image_set(real_split, SAMPLE_IDS)
    first = tmp_path / "first"
    train(small_config(epochs=1), RunOptions(data=tiny_data, out=first, progress=False,
                                             steps_per_epoch=1, max_val_frames=1))
    cfg = small_config(epochs=1)
    opts = RunOptions(data=[tiny_data, kitti_root], train_split=["train", real_split],
                      mix=[1.0, 3.0], val_data=[tiny_data, kitti_root],
                      val_split=["val", real_split], out=tmp_path / "mixed", progress=False,
                      steps_per_epoch=1, max_val_frames=1, init=first / "last.pt")
    run = train_module._start(cfg, opts)
    assert [len(d) for d in run.datasets] == [4, 3] and run.datasets[1].source == 1
    assert run.mix.counts.tolist() == [2, 5]  # 7 draws an epoch, a quarter of them synthetic
    assert [v.label for v in run.val_sets] == ["", kitti_root.name]
    init = load_checkpoint(first / "last.pt")["model"]
    for k, v in run.model.state_dict().items():
        assert torch.equal(v, init[k]), k
    assert run.step == 0 and run.start_epoch == 0  # a new schedule, not a resume
    row = train(cfg, opts)
    assert "3d_R40_moderate" in row and f"{kitti_root.name}/3d_R40_moderate" in row
    header = (tmp_path / "mixed" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert f"{kitti_root.name}/bev_R40_moderate" in header
    assert load_checkpoint(tmp_path / "mixed" / "last.pt")["data"] == f"{tiny_data}, {kitti_root}"

    other = tmp_path / "paper.pt"
    paper = get_config("paper")
    torch.save({**load_checkpoint(first / "last.pt"), "config": paper.to_dict(),
                "model": Yolo3D(paper).state_dict()}, other)
    with pytest.raises(ValueError, match="paper preset.*do not fit"):
        train_module._start(cfg, RunOptions(data=tiny_data, out=tmp_path / "x", init=other,
                                            progress=False))
    # A head that gains direction bins keeps each anchor's channels; the new ones start afresh.
    binned = cfg.replace(direction_bins=2)
    run = train_module._start(binned, RunOptions(data=tiny_data, out=tmp_path / "z",
                                                 init=first / "last.pt", progress=False))
    head = run.model.state_dict()["net.head.weight"]
    a, old = cfg.num_anchors_per_cell, cfg.anchor_channels
    fresh = Yolo3D(binned).state_dict()["net.head.weight"]
    assert torch.equal(head.view(a, old + 2, -1)[:, :old], init["net.head.weight"].view(a, old, -1))
    assert head.shape == fresh.shape and not torch.equal(head, fresh)
    for k, v in run.model.state_dict().items():
        if not k.startswith("net.head."):
            assert torch.equal(v, init[k]), k
    # A finer head (the last pool gone, output stride 4) keeps every convolution's weights,
    # although nn.Sequential numbers the body's modules differently.
    layers = list(cfg.net_layers)
    layers.pop(max(i for i, layer in enumerate(layers) if layer[0] == "pool"))
    finer = cfg.replace(net_layers=tuple(layers))
    assert finer.output_stride == cfg.output_stride // 2
    run = train_module._start(finer, RunOptions(data=tiny_data, out=tmp_path / "s4",
                                                init=first / "last.pt", progress=False))
    convs = [m for m in run.model.net.body if isinstance(m, torch.nn.Conv2d)]
    norms = [m for m in run.model.net.body if isinstance(m, torch.nn.BatchNorm2d)]
    start = Yolo3D(cfg)
    start.load_state_dict(init)
    for mine, theirs in zip(convs + norms,
                            [m for m in start.net.body if isinstance(m, torch.nn.Conv2d)]
                            + [m for m in start.net.body if isinstance(m, torch.nn.BatchNorm2d)]):
        assert torch.equal(mine.weight, theirs.weight)
    assert torch.equal(norms[-1].running_var, [m for m in start.net.body
                                               if isinstance(m, torch.nn.BatchNorm2d)][-1].running_var)
    assert len(convs) == 13 and torch.equal(run.model.net.head.weight, start.net.head.weight)
    # A body that ends two layers sooner keeps the weights of the convolutions it has.
    short = finer.replace(net_layers=finer.net_layers[:-2])
    run = train_module._start(short, RunOptions(data=tiny_data, out=tmp_path / "short",
                                                init=first / "last.pt", progress=False))
    kept = [m for m in run.model.net.body if isinstance(m, torch.nn.Conv2d)]
    assert len(kept) == 11 and all(torch.equal(a.weight, b.weight) for a, b in zip(kept, convs))
    assert torch.equal(run.model.net.head.weight, start.net.head.weight)
    # A neck on the same body keeps the body and starts its 'up' layer afresh; the head too
    # where the neck gives it another width (32 + the skip's 64, not the body's 128).
    for width, head_kept in ((64, True), (32, False)):
        neck = cfg.replace(net_layers=cfg.net_layers + (("up", width),))
        run = train_module._start(neck, RunOptions(data=tiny_data, out=tmp_path / f"n{width}",
                                                   init=first / "last.pt", progress=False))
        mine = run.model.state_dict()
        assert all(torch.equal(mine[k], v) for k, v in init.items() if k.startswith("net.body."))
        ups = [k for k in mine if k not in init]
        assert ups and all(k.startswith("net.body.42.") for k in ups)
        assert torch.equal(mine["net.head.bias"], init["net.head.bias"]) == head_kept
    # And back from a neck to a body without one (the stride-4 body): its convolutions carry
    # over, its 'up' layer is left behind (it was mapped onto a convolution's index before).
    # The 64-wide neck, whose head reads 128 channels, as the stride-4 body's does.
    neck = cfg.replace(net_layers=cfg.net_layers + (("up", 64),))
    run = train_module._start(neck, RunOptions(data=tiny_data, out=tmp_path / "n64b",
                                               init=first / "last.pt", progress=False))
    neck_pt = tmp_path / "neck.pt"
    torch.save({**load_checkpoint(first / "last.pt"), "config": neck.to_dict(),
                "model": run.model.state_dict()}, neck_pt)
    back = train_module._start(finer, RunOptions(data=tiny_data, out=tmp_path / "back",
                                                 init=neck_pt, progress=False))
    ours = [m.weight for m in back.model.net.body if isinstance(m, torch.nn.Conv2d)]
    theirs = [m.weight for m in run.model.net.body if isinstance(m, torch.nn.Conv2d)]
    assert len(ours) == len(theirs) == 13 and all(torch.equal(a, b) for a, b in zip(ours, theirs))
    with pytest.raises(ValueError, match="2 --mix values for 3 data roots"):
        train_module._start(cfg, RunOptions(data=[tiny_data] * 3, mix=[1, 1], out=tmp_path / "y",
                                            progress=False))


def test_a_ground_truth_database_feeds_every_data_set(tiny_data, kitti_real_root, tmp_path):
    """--gt-database: real objects are pasted into the synthetic frames; a database the run
    cannot use is refused before any work."""
    cfg = small_config(epochs=1)
    db = tmp_path / "db.npz"
    real_ids = kitti.read_image_set(kitti_real_root / "ImageSets" / "trainval.txt")[:20]
    build_database(kitti_real_root, real_ids, cfg, progress=False).save(db)
    pasting = cfg.replace(train=dataclasses.replace(cfg.train, gt_paste=(10, 0, 0)))
    opts = RunOptions(data=[tiny_data, tiny_data], out=tmp_path / "run", progress=False,
                      steps_per_epoch=1, max_val_frames=1, gt_database=db)
    run = train_module._start(pasting, opts)
    assert all(d.database is not None and len(d.database) > 0 for d in run.datasets)
    plain = KittiDataset(tiny_data, run.datasets[0].frame_ids, pasting, train=True)
    assert sum(len(d["gt_boxes"]) for d in (run.datasets[0][i] for i in range(4))) > \
        sum(len(d["gt_boxes"]) for d in (plain[i] for i in range(4)))
    assert "total" in train(pasting, opts)
    with pytest.raises(ValueError, match="train.gt_paste is off"):
        train_module._start(cfg, opts)
    other = cfg.replace(classes=("Car",), anchors=cfg.anchors[:1],
                        train=dataclasses.replace(cfg.train, gt_paste=(5,)))
    with pytest.raises(ValueError, match="are not this run's"):
        train_module._start(other, opts)


def test_direction_bins_train_and_log_their_term(tiny_data, tmp_path):
    cfg = small_config(epochs=1).replace(direction_bins=2)
    row = train(cfg, RunOptions(data=tiny_data, out=tmp_path, progress=False, steps_per_epoch=2,
                                max_val_frames=1))
    assert row["dir"] > 0 and math.isfinite(row["total"])
    header = (tmp_path / "steps.csv").read_text().splitlines()[0].split(",")
    assert header.index("cls") < header.index("dir") < header.index("total")
    assert " dir " in train_module.format_epoch(row)


def test_two_ranks_stay_in_step(tiny_data, tmp_path):
    config = tmp_path / "cfg.json"
    cfg = small_config(epochs=2).to_dict()
    config.write_text(json.dumps({k: cfg[k] for k in ("x_range", "y_range", "max_voxels", "train")}))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
         str(29500 + os.getpid() % 1000), "-m", "yolo3d.cli", "train", "--data", str(tiny_data),
         "--out", str(tmp_path / "run"), "--preset", "fast", "--config", str(config),
         "--steps-per-epoch", "2", "--max-val-frames", "1", "--quiet", "--device", "cpu"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert len(rows) == 2
    for row in rows:
        sums = json.loads(row["rank_checksums"])
        assert len(sums) == 2 and sums[0] == sums[1]
    assert rows[0]["rank_checksums"] != rows[1]["rank_checksums"]  # the weights did move


def test_dataset_items_and_batches(tiny_data):
    cfg = small_config(epochs=1, augment=True)
    frame = load_frame(tiny_data, "000000", cfg)
    labels = kitti.read_labels(tiny_data / "training" / "label_2" / "000000.txt")
    n_learn = int(np.isin(labels.type, cfg.classes).sum())
    assert len(frame.boxes) + (frame.ignore.shape[0] - int((labels.type == "Van").sum())) == n_learn
    assert set(frame.classes.tolist()) <= {0, 1, 2}
    ds = KittiDataset(tiny_data, ["000000", "000001"], cfg, train=True)
    a, b = ds[0], ds[0]
    assert np.array_equal(a["voxels"], b["voxels"])  # augmentation seeded by (seed, epoch, index)
    ds.set_epoch(1)
    assert not np.array_equal(ds[0]["voxels"], a["voxels"])
    batch = collate([ds[0], ds[1]])
    assert batch["coords"].shape[1] == 4 and set(batch["coords"][:, 0].tolist()) == {0, 1}
    h, w = cfg.output_grid
    assert batch["obj"].shape == (2, h, w, cfg.num_anchors_per_cell)
    assert batch["voxels"].shape[1:] == (cfg.max_points_per_voxel, 7)


def test_learning_rate_schedule():
    cfg = small_config(epochs=1)
    lrs = [lr_at(s, 100, cfg) for s in range(101)]
    assert lrs[0] == pytest.approx(cfg.train.lr * 0.1)
    assert max(lrs) == pytest.approx(cfg.train.lr, rel=1e-3)
    assert lrs[-1] == pytest.approx(cfg.train.lr * 0.01)


def _near_field(labels: kitti.Labels) -> kitti.Labels:
    """The objects whose centre lies a 1.6 m cell or more inside the fine-tune's crop (x < 38.4 m
    ahead, |y| < 19.2 m), in the camera frame: z ahead, x to the right."""
    keep = (labels.location[:, 2] < 36.0) & (np.abs(labels.location[:, 0]) < 17.6)
    return labels[keep]


def test_a_short_fine_tune_on_real_frames_beats_the_synthetic_start(kitti_real_root, tmp_path,
                                                                    deterministic_two_threads):
    """128 steps on the real frames of two thirds of the drives raise Car AP_BEV on the other
    third's drives above the synthetic-only model's. The validation fold is the one of most
    drives (14 drives, 30 frames; benchmarks/results/real_folds3). To fit the suite, the frames
    are cropped to 38.4 x 38.4 m (a quarter of the range: the network is convolutional, the
    start's weights fit) and the near field alone is evaluated."""
    from yolo3d.model.eval.evaluation import evaluate_labels
    from yolo3d.model.predict import predict_frames

    start = REPO / "checkpoints" / "synthetic_fast" / "last.pt"
    folds = REPO / "benchmarks" / "results" / "real_folds3" / "fold2"
    _, cfg, state = model_from_checkpoint(start)
    cfg = cfg.replace(x_range=(0.0, 38.4), y_range=(-19.2, 19.2))
    val = kitti.read_image_set(folds / "val.txt")

    def car_bev(weights: dict) -> float:
        model = Yolo3D(cfg)
        model.load_state_dict(weights)
        gts, dts = predict_frames(model, kitti_real_root, val, cfg, torch.device("cpu"),
                                  cfg.eval_score_threshold)
        result = evaluate_labels([_near_field(g) for g in gts], [_near_field(d) for d in dts],
                                 classes=("Car",))
        return result.to_json()["ap"]["strict"]["Car"]["bev"]["R40"]["moderate"]

    before = car_bev(state["model"])
    tuned = cfg.replace(train=dataclasses.replace(cfg.train, epochs=8, workers=0, val_every=1000))
    train(tuned, RunOptions(data=kitti_real_root, train_split=folds / "train.txt",
                            val_split=folds / "val.txt", max_val_frames=1, init=start,
                            out=tmp_path, progress=False))
    after = car_bev(load_checkpoint(tmp_path / "last.pt")["model"])
    # Measured (docs/testing.md, "The real fine-tune test"): this test 31.7 -> 44.6 (45.3 with
    # ATen's scalar kernels); the same run at one thread, seeds 0 / 1 / 2: 31.7 -> 43.8 / 42.3 /
    # 42.0, and the other two folds (seed 0) 39.7 -> 56.5 and 42.3 -> 59.2. With x and y
    # swapped in the box targets (a broken pipeline): 31.7 -> 2.4. 5 points is half the
    # smallest gain measured.
    assert after >= before + 5.0, (before, after)
