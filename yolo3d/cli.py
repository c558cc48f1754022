"""The `yolo3d` command: one subcommand per job. Each imports what it needs only when it runs,
so `yolo3d --help` and the torch-free subcommands work without torch installed."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from yolo3d import __version__


def _synth(args: argparse.Namespace) -> int:
    from yolo3d.model.synth.dataset import generate_dataset

    summary = generate_dataset(Path(args.out), frames=args.frames, seed=args.seed,
                               workers=args.workers, val_fraction=args.val_fraction,
                               furniture=args.furniture)
    print(summary.describe())
    return 0


def _gt_database(args: argparse.Namespace) -> int:
    import time

    from yolo3d.model.config import get_config
    from yolo3d.model.results import split_frame_ids
    from yolo3d.model.train.gt_database import build_database

    config = get_config(args.preset)
    ids = split_frame_ids(Path(args.data), args.split)
    start = time.perf_counter()
    database = build_database(Path(args.data), ids, config)
    database.save(Path(args.out))
    print(database.describe(config.train.gt_min_points))
    print(f"{len(database)} objects from {len(ids)} frames in {time.perf_counter() - start:.1f} s; "
          f"wrote {args.out}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from yolo3d.model.pictures import render_frame

    written = render_frame(Path(args.data), args.frame, Path(args.out),
                           predictions=Path(args.pred) if args.pred else None,
                           split=args.split, camera=not args.no_camera)
    for path in written:
        print(path)
    return 0


def _eval(args: argparse.Namespace) -> int:
    import json

    from yolo3d.model.eval.evaluation import evaluate
    from yolo3d.model.eval.report import format_table, plot_pr_curves

    result = evaluate(Path(args.gt), Path(args.pred),
                      split_file=Path(args.split) if args.split else None,
                      classes=tuple(args.classes), missing=args.missing_pred)
    print(format_table(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2))
        print(f"wrote {args.json}")
    if args.plots:
        for path in plot_pr_curves(result, Path(args.plots)):
            print(f"wrote {path}")
    return 0


def _model_info(args: argparse.Namespace) -> int:
    from yolo3d.model.config import get_config
    from yolo3d.model.model_info import format_model_info

    print(format_model_info(get_config(args.preset)))
    return 0


def _split(args: argparse.Namespace) -> int:
    from yolo3d.model.train.splits import (format_folds, grouped_folds, read_drives,
                                           root_frame_ids, write_folds)

    root = Path(args.data)
    groups = read_drives(Path(args.drives) if args.drives else root / "drives.txt")
    folds = grouped_folds(root_frame_ids(root), groups, args.folds, args.seed)
    table = format_folds(root, folds, groups)  # reads every label before anything is written
    write_folds(Path(args.out), folds)
    print(table)
    print(f"wrote {args.out}/fold0..{len(folds) - 1}/{{train,val}}.txt")
    return 0


def _train_config(args: argparse.Namespace):
    """The preset, then a JSON config file, then the command line's explicit overrides ->
    (config, the train fields the command line set)."""
    from yolo3d.model.config import Config

    train_over = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size),
                                    ("lr", args.lr), ("workers", args.workers),
                                    ("val_every", args.val_every),
                                    ("precision", args.precision)) if v is not None}
    seed = {} if args.seed is None else {"seed": args.seed}
    return Config.from_layers(args.preset, args.config, train=train_over, **seed), train_over


def _train(args: argparse.Namespace) -> int:
    from yolo3d.model.train.loop import train
    from yolo3d.model.train.options import RunOptions

    config, overrides = _train_config(args)
    opts = RunOptions(data=[Path(d) for d in args.data], out=Path(args.out), resume=args.resume,
                      val_data=[Path(d) for d in args.val_data] if args.val_data else None,
                      mix=args.mix, train_split=args.train_split or "train",
                      val_split=args.val_split or "val",
                      init=Path(args.init) if args.init else None,
                      gt_database=Path(args.gt_database) if args.gt_database else None,
                      device=args.device, max_train_frames=args.max_train_frames,
                      max_val_frames=args.max_val_frames, steps_per_epoch=args.steps_per_epoch,
                      stop_after=args.stop_after_epochs,
                      progress=not args.quiet, extra=overrides)
    train(config, opts)
    return 0


def _predict(args: argparse.Namespace) -> int:
    from yolo3d.model.results import predict_to_dir, split_frame_ids

    ids = split_frame_ids(Path(args.data), args.split)
    if args.ray is not None:  # the same pipeline, mapped over the frames by Ray Data actors
        if args.checkpoint:
            raise ValueError("--ray runs a bundle (--model); --checkpoint runs in this process")
        from yolo3d.ray_predict import predict_with_ray

        run = predict_with_ray(args.ray, Path(args.data), ids, Path(args.out), model=args.model,
                               provider=args.provider, precision=args.precision,
                               score_threshold=args.score_threshold, replicas=args.replicas,
                               cpus_per_replica=args.cpus_per_replica)
        print(f"wrote {run.frames} result files to {args.out}")
        return 0
    if args.replicas is not None or args.cpus_per_replica is not None:
        raise ValueError("--replicas and --cpus-per-replica size the actors of --ray")
    if args.checkpoint:  # the PyTorch model, as training validates it: on the camera's view
        from yolo3d.model.predict import checkpoint_detector

        detect, config = checkpoint_detector(Path(args.checkpoint), args.device,
                                             args.score_threshold)
        crop_to_fov = config.train.crop_to_fov
    else:  # the bundle, through the very pipeline the server runs: on the whole cloud
        from yolo3d.server.pipeline import Pipeline

        pipeline = Pipeline(args.model, provider=args.provider, precision=args.precision)
        config, crop_to_fov = pipeline.config, False
        thr = config.eval_score_threshold if args.score_threshold is None else args.score_threshold
        print(f"model {pipeline.bundle.name} ({config.preset}, {pipeline.bundle.hash}) "
              f"on {pipeline.runtime}", file=sys.stderr)

        def detect(points):
            return pipeline.detect(points, score_threshold=thr).detections
    n = predict_to_dir(detect, Path(args.data), ids, Path(args.out), config, crop_to_fov)
    print(f"wrote {n} result files to {args.out}")
    return 0


def _export(args: argparse.Namespace) -> int:
    from yolo3d.export.bundle import export_bundle

    precisions = tuple(p.strip() for p in args.precisions.split(","))
    manifest = export_bundle(Path(args.checkpoint), Path(args.out), name=args.name,
                             precisions=precisions,
                             calibration_data=Path(args.calibration_data) if args.calibration_data else None,
                             progress=True)
    from yolo3d.server.bundle import load_bundle

    bundle = load_bundle(manifest.parent)  # what the server will check, checked now
    print(f"bundle {bundle.name}: preset {bundle.preset}, precisions {', '.join(bundle.precisions)}, "
          f"hash {bundle.hash}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    given = {k: getattr(args, k) for k in ("model", "host", "port", "workers", "provider",
                                           "precision", "threads") if getattr(args, k) is not None}
    if args.ray is not None:  # the same app on Ray Serve: its replicas, its queue
        from yolo3d.server.ray_serve import serve_on_ray

        return serve_on_ray(given, args.ray, replicas=args.replicas,
                            max_replicas=args.max_replicas,
                            cpus_per_replica=args.cpus_per_replica)
    if (args.replicas, args.max_replicas, args.cpus_per_replica) != (None, None, None):
        raise ValueError("--replicas, --max-replicas and --cpus-per-replica size the Ray Serve "
                         "deployment of --ray")
    from yolo3d.server.serve import serve

    return serve(given)  # the command line over YOLO3D_* variables over defaults


def _add_ray_arguments(p: argparse.ArgumentParser, what: str, replicas: str) -> None:
    """--ray [ADDRESS], --replicas, --cpus-per-replica on subcommand parser `p`, `what` --ray
    does and `replicas` the default of --replicas in their help -> None."""
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help=f"{what}: on a Ray started for this command (no ADDRESS), the one "
                        "running here (auto) or a cluster's (HOST:PORT); pip install 'yolo3d[ray]'")
    p.add_argument("--replicas", type=int, default=None,
                   help=f"with --ray: copies of the model (default: {replicas})")
    p.add_argument("--cpus-per-replica", type=int, default=None,
                   help="with --ray: CPUs each replica holds, and its onnxruntime threads "
                        "(default 1)")


def build_parser() -> argparse.ArgumentParser:
    from yolo3d.model.config import TRAIN_PRECISIONS  # torch-free, like the parser
    parser = argparse.ArgumentParser(prog="yolo3d", description="3D YOLO: LiDAR 3D object detection (synthetic data, training, KITTI evaluation, serving).")
    parser.add_argument("--version", action="version", version=f"yolo3d {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("synth", help="generate a synthetic LiDAR data set in the KITTI layout")
    p.add_argument("--out", required=True, help="output folder (KITTI layout)")
    p.add_argument("--frames", type=int, required=True, help="number of frames")
    p.add_argument("--seed", type=int, default=0, help="seed: the same seed gives the same data")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: the number of CPU cores)")
    p.add_argument("--val-fraction", type=float, default=0.5,
                   help="share of frames listed in ImageSets/val.txt (default 0.5, as KITTI's split)")
    p.add_argument("--furniture", action="store_true",
                   help="add unlabelled street furniture (bicycle racks with riderless bicycles, bins, "
                        "bollards, cabinets, low walls, skips, advertising columns): negatives")
    p.set_defaults(func=_synth)

    p = sub.add_parser("gt-database", help="collect the labelled objects of a split, with their "
                                           "points, for ground-truth sampling in training")
    p.add_argument("--data", required=True, help="KITTI-layout root (holding training/)")
    p.add_argument("--split", required=True,
                   help="the frames: an ImageSets name (train) or a list file; give the "
                        "training split only, so no validation object is pasted into training")
    p.add_argument("--out", required=True, help="the database to write, FILE.npz")
    p.add_argument("--preset", default="fast",
                   help="the config whose classes and label rules apply (default fast)")
    p.set_defaults(func=_gt_database)

    p = sub.add_parser("show", help="render a frame as a bird's-eye-view PNG (and the camera view)")
    p.add_argument("--data", required=True, help="KITTI-layout root (holding training/)")
    p.add_argument("--frame", required=True, help="frame id, e.g. 000001")
    p.add_argument("--out", required=True, help="output PNG for the bird's-eye view")
    p.add_argument("--pred", default=None,
                   help="folder of KITTI result files: draw its boxes in red")
    p.add_argument("--split", default="training", help="training or testing (default training)")
    p.add_argument("--no-camera", action="store_true", help="skip the camera picture")
    p.set_defaults(func=_show)

    p = sub.add_parser("eval", help="KITTI object evaluation (bbox, BEV, 3D, AOS; R11 and R40)")
    p.add_argument("--gt", required=True, help="ground-truth label folder, or a KITTI root")
    p.add_argument("--pred", required=True, help="folder of KITTI result files")
    p.add_argument("--split", default=None, help="the frames to evaluate: an ImageSets file, or its name in the --gt root's ImageSets/ (val)")
    p.add_argument("--classes", nargs="+", default=["Car", "Pedestrian", "Cyclist"])
    p.add_argument("--json", default=None, help="write the nested AP dictionary as JSON here")
    p.add_argument("--plots", default=None, help="write precision-recall PNGs into this folder")
    p.add_argument("--missing-pred", choices=("error", "empty"), default="error",
                   help="a frame without a result file: an error, as the devkit (default), or a "
                        "frame with no detections")
    p.set_defaults(func=_eval)

    p = sub.add_parser("train", help="train the detector on a KITTI-layout data set")
    p.add_argument("--data", required=True, action="append",
                   help="KITTI-layout root with ImageSets/train.txt, val.txt; repeat it to train "
                        "on several at once")
    p.add_argument("--mix", type=float, nargs="+", default=None,
                   help="sampling weight of each --data, e.g. --mix 0.5 0.5: each gets that share "
                        "of every epoch (default: in proportion to their frames)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, metrics, loss curve)")
    p.add_argument("--val-data", default=None, action="append",
                   help="validate on this KITTI-layout root (default: the first --data); repeat "
                        "it to validate on several, the first deciding best.pt")
    for flag, roots, default in (("--train-split", "--data", "train"),
                                 ("--val-split", "--val-data", "val")):
        p.add_argument(flag, action="append", default=None,
                       help=f"the frames of each {roots}: an ImageSets name or a list file (once "
                            f"for all, or once per {roots}; default {default})")
    p.add_argument("--init", default=None,
                   help="start from this checkpoint's weights, with a new optimiser and schedule "
                        "(fine-tuning); ignored when --resume continues the run")
    p.add_argument("--gt-database", help="paste its objects into the training frames "
                                          "(yolo3d gt-database; counts: train.gt_paste)")
    p.add_argument("--preset", default="fast", help="paper or fast (default fast)")
    p.add_argument("--config", default=None,
                   help="JSON file of config fields overriding the preset (train.* nested under 'train')")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--workers", type=int, default=None, help="DataLoader worker processes")
    p.add_argument("--val-every", type=int, default=None, help="validate every K epochs")
    p.add_argument("--precision", choices=TRAIN_PRECISIONS, default=None,
                   help="mixed: autocast, float16 with loss scaling on CUDA, bfloat16 on a CPU "
                        "(a run about 1.4x faster on a CPU with AMX); auto (default): mixed on "
                        "CUDA, fp32 on a CPU")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last.pt, exactly as it was configured "
                        "(an explicit --epochs extends it, an explicit --precision changes it)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if available)")
    p.add_argument("--max-train-frames", type=int, default=None, help="use only the first N train frames")
    p.add_argument("--max-val-frames", type=int, default=None, help="use only the first N val frames")
    p.add_argument("--steps-per-epoch", type=int, default=None, help="cap the steps of an epoch")
    p.add_argument("--stop-after-epochs", type=int, default=None,
                   help="run at most N epochs now (a time-boxed session); --resume continues")
    p.add_argument("--quiet", action="store_true", help="no progress bars or epoch lines")
    p.set_defaults(func=_train)

    p = sub.add_parser("predict", help="write KITTI result files for a split (a bundle through the served pipeline, or a checkpoint)")
    p.add_argument("--data", required=True, help="KITTI-layout root")
    p.add_argument("--split", default="val", help="ImageSets name or a list file (default val)")
    p.add_argument("--out", required=True, help="folder for the result files")
    p.add_argument("--model", default=None, help="bundle folder (default: the bundle that ships)")
    p.add_argument("--provider", default="auto", help="auto, cuda, openvino or cpu (bundle only)")
    p.add_argument("--precision", default="auto", help="auto, fp32, fp16, bf16 or int8 (bundle only)")
    p.add_argument("--checkpoint", default=None,
                   help="run this PyTorch checkpoint instead of a bundle (needs torch)")
    p.add_argument("--score-threshold", type=float, default=None,
                   help="default: the config's evaluation threshold (low, to trace the PR curve)")
    p.add_argument("--device", default=None, help="torch device, with --checkpoint")
    _add_ray_arguments(p, "map the bundle over the frames with Ray Data",
                       "as many as the cluster's CPUs hold")
    p.set_defaults(func=_predict)

    p = sub.add_parser("export", help="export a checkpoint as a model bundle (ONNX graphs + model.json)")
    p.add_argument("--checkpoint", required=True, help="a checkpoint of `yolo3d train`")
    p.add_argument("--out", required=True, help="bundle folder to write, e.g. bundles/NAME")
    p.add_argument("--name", default=None, help="the bundle's name (default: the folder's)")
    p.add_argument("--precisions", default="fp32,fp16",
                   help="comma-separated variants among fp32, fp16, int8 (default fp32,fp16; int8 "
                        "loses most of the AP of this model: docs/export.md)")
    p.add_argument("--calibration-data", default=None,
                   help="KITTI-layout root whose frames calibrate int8 (synthetic frames do)")
    p.set_defaults(func=_export)

    p = sub.add_parser("serve", help="serve a model bundle over HTTP (FastAPI + onnxruntime)")
    p.add_argument("--model", default=None,
                   help="bundle folder (default: $YOLO3D_MODEL, else the bundle that ships)")
    p.add_argument("--host", default=None, help="default 127.0.0.1 ($YOLO3D_HOST)")
    p.add_argument("--port", type=int, default=None, help="default 8000 ($YOLO3D_PORT)")
    p.add_argument("--workers", type=int, default=None, help="worker processes, default 1")
    p.add_argument("--provider", default=None, help="auto (default), cuda, openvino or cpu")
    p.add_argument("--precision", default=None, help="auto (default), fp32, fp16, bf16 or int8")
    p.add_argument("--threads", type=int, default=None,
                   help="onnxruntime threads of the 3dnet graph (the VFE runs on one)")
    _add_ray_arguments(p, "serve on Ray Serve, the same API", "1")
    p.add_argument("--max-replicas", type=int, default=None,
                   help="with --ray: autoscale between --replicas and this many")
    p.set_defaults(func=_serve)

    from yolo3d.client.command import add_parser as add_detect_parser

    add_detect_parser(sub)

    p = sub.add_parser("model-info", help="parameters and multiply-accumulates per layer")
    p.add_argument("--preset", default="fast", help="paper or fast (default fast)")
    p.set_defaults(func=_model_info)

    p = sub.add_parser("split", help="k train/val folds of a KITTI-layout root, split by drive")
    p.add_argument("--data", required=True, help="KITTI-layout root (its ImageSets/trainval.txt, "
                                                 "else every velodyne frame)")
    p.add_argument("--drives", default=None,
                   help="frame id -> raw drive file (default: ROOT/drives.txt)")
    p.add_argument("--folds", type=int, default=5, help="number of folds (default 5)")
    p.add_argument("--seed", type=int, default=0, help="orders drives of equal size (default 0)")
    p.add_argument("--out", required=True, help="folder for fold{i}/train.txt and val.txt")
    p.set_defaults(func=_split)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:
        # Output piped into `head` and the reader left: not an error of ours or the user's.
        sys.stderr.close()
        return 0
    except (FileNotFoundError, ValueError) as e:
        # A user's mistake (a missing file, a malformed label) gets one clear line, no traceback.
        print(f"yolo3d {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
