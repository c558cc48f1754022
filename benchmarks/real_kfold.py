"""Grouped k-fold over the real frames' drives: one row a recipe, the ablation of issue 16.

For each recipe and fold it trains on the fold's training drives (``yolo3d train``), predicts
the fold's validation drives (``yolo3d predict``) and evaluates them (``yolo3d eval``). Every
real frame is then predicted by a model that never saw its drive, so the folds' predictions
also pool into one out-of-fold evaluation over all frames, which is far steadier than any one
fold's handful of pedestrians. Prints, per recipe, the pooled AP and the folds' mean and spread.

    yolo3d split --data ../shared/kitti_real --folds 3 --seed 0 --out runs/folds3
    python benchmarks/real_kfold.py --recipes finetune database --out runs/kfold

(the split is seeded: benchmarks/results/real_folds3 holds the lists it wrote for the model card)

Resumable: a fold whose predictions exist is skipped, a training run with a last.pt resumes.
Set OMP_NUM_THREADS=1 to run two of these side by side on two cores.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from yolo3d.model.config import get_config

ROOT = Path(__file__).resolve().parents[1]
YOLO3D = [sys.executable, "-m", "yolo3d.cli"]
START = ROOT / "checkpoints" / "synthetic_fast" / "last.pt"  # the synthetic-only model

# Cumulative: each row adds one lever to the row above it (config layers as JSON).
RECIPES: dict[str, dict] = {
    "synthetic": {"train": False},
    "real": {"init": False, "config": {}},
    "finetune": {"config": {}},
    "database": {"database": True, "config": {"train": {"gt_paste": [10, 8, 8]}}},
    "direction": {"database": True,
                  "config": {"direction_bins": 2, "train": {"gt_paste": [10, 8, 8]}}},
    "height": {"database": True,
               "config": {"direction_bins": 2, "level_ground": True,
                          "train": {"gt_paste": [10, 8, 8], "z_shift": 0.1, "tilt": 0.02}}},
    # Half of every batch synthetic (--synthetic), for 1.8x the steps: what kept the direction
    # bins and the synthetic world from being forgotten in a fold-1 trial.
    "mixed": {"database": True, "synthetic": True, "mix": [0.5, 0.5], "steps_per_epoch": 38,
              "epochs": 12,
              "config": {"direction_bins": 2, "level_ground": True,
                         "train": {"gt_paste": [10, 8, 8], "z_shift": 0.1, "tilt": 0.02}}},
}


def _finer(layers: tuple) -> list:
    """The fast preset's 3DNet without its last pool: output stride 4 (0.8 m cells, the
    thesis' own grid) for 1.3x the MACs; the convolutions keep the start's weights."""
    last = max(i for i, layer in enumerate(layers) if layer[0] == "pool")
    return [list(layer) for i, layer in enumerate(layers) if i != last]


# The head change of issue 16 item 5, on top of the mixed row.
RECIPES["stride4"] = {**RECIPES["mixed"],
                      "config": {**RECIPES["mixed"]["config"],
                                 "net_layers": _finer(get_config("fast").net_layers)}}
# The stride-4 head at about the stride-8 head's cost: the fast preset's own body, then one 'up'
# layer back to stride 4 whose output meets the body's stride-4 map (a neck, as SECOND and
# PointPillars have); the head reads both. On the mixed row, like stride4.
RECIPES["neck"] = {**RECIPES["mixed"],
                   "config": {**RECIPES["mixed"]["config"],
                              "net_layers": [*map(list, get_config("fast").net_layers),
                                             ["up", 64]]}}
# The stride-4 head without its last two layers (a 1x1 and a 3x3 conv at stride 4: 0.72 of
# its 3.66 GMACs past the sparse first conv), the head reading the 3x3 conv before them; every
# weight kept has the start's values (--init).
RECIPES["stride4_short"] = {**RECIPES["stride4"],
                            "config": {**RECIPES["stride4"]["config"],
                                       "net_layers": _finer(get_config("fast").net_layers)[:-2]}}
# Hard negatives (issue 16 item 6), a branch off the height row (its 128 steps, not mixed's
# 456, to be measured in one session): the 16 most confident empty predictors of each frame
# count again, twice as much (lambda_hard 2 against lambda_noobj 0.5).
RECIPES["negatives"] = {**RECIPES["height"],
                        "config": {**RECIPES["height"]["config"], "hard_negatives": 16,
                                   "lambda_hard": 2.0}}
# Synthetic clutter closer to the real one (issue 16 item 6), on the stride-4 row: the same 300
# streets (seed 100) with unlabelled street furniture, `yolo3d synth --out
# runs/synth300_furniture --frames 300 --seed 100 --val-fraction 0.1 --furniture`.
RECIPES["furniture"] = {**RECIPES["stride4"], "synthetic": "runs/synth300_furniture"}
# The stride-4 row trained 4x as long (48 epochs of 38 steps: 1,824 steps): the model card
# finds it underfit at 456 (its Car 3D on its own training frames is below the 3-fold's).
RECIPES["stride4_long"] = {**RECIPES["stride4"], "epochs": 48}
# Twice as long (24 epochs of 38 steps: 912 steps), the run that fits one session with its
# three folds side by side (about two hours here): which way the budget points.
RECIPES["stride4_2x"] = {**RECIPES["stride4"], "epochs": 24}
SHOWN = [("Car", "bbox"), ("Car", "bev"), ("Car", "3d"), ("Car", "aos"),
         ("Pedestrian", "bev"), ("Pedestrian", "3d"), ("Cyclist", "bev"), ("Cyclist", "3d")]


def run(args: list, log: Path) -> None:
    with log.open("a") as out:
        subprocess.run(["nice", "-n", "10", *map(str, args)], check=True, stdout=out,
                       stderr=subprocess.STDOUT, cwd=ROOT)


def fold_model(recipe: dict, fold: Path, out: Path, opts) -> Path:
    """Train one fold (or resume it); returns the checkpoint to predict with."""
    if recipe.get("train", True) is False:
        return START
    out.mkdir(parents=True, exist_ok=True)
    log = out / "log.txt"
    args = [*YOLO3D, "train", "--data", opts.data, "--train-split", fold / "train.txt",
            "--val-data", opts.data, "--val-split", fold / "val.txt",
            "--epochs", recipe.get("epochs", opts.epochs), "--val-every", 1000,
            "--seed", opts.seed, "--out", out, "--quiet"]
    if recipe.get("synthetic"):  # a second source, its own train split, weighted by --mix
        synthetic = recipe["synthetic"] if isinstance(recipe["synthetic"], str) else opts.synthetic
        args += ["--data", synthetic, "--train-split", "train",
                 "--mix", *recipe["mix"], "--steps-per-epoch", recipe["steps_per_epoch"]]
    if recipe.get("init", True):
        args += ["--init", START]
    if recipe.get("database"):
        database = fold / "gt_database.npz"
        if not database.exists():
            run([*YOLO3D, "gt-database", "--data", opts.data, "--split", fold / "train.txt",
                 "--out", database], log)
        args += ["--gt-database", database]
    config = out / "recipe.json"
    config.write_text(json.dumps(recipe.get("config", {})))
    args += ["--config", config]
    if (out / "last.pt").exists():
        args.append("--resume")
    run(args, log)
    return out / "last.pt"


def evaluate(pred: Path, split: Path, out: Path, opts) -> dict:
    run([*YOLO3D, "eval", "--gt", opts.data, "--pred", pred, "--split", split,
         "--json", out], out.with_suffix(".log"))
    return json.loads(out.read_text())["ap"]["strict"]


def fold_eval(work: Path, fold: Path, opts) -> dict:
    """A fold's own evaluation (its eval.json, made once): the AP of its model on its drives."""
    out = work / "eval.json"
    if out.exists():
        return json.loads(out.read_text())["ap"]["strict"]
    return evaluate(work / "val", fold / "val.txt", out, opts)


def recipe_row(name: str, opts) -> dict | None:
    """Train, predict and evaluate the recipe's folds (those of --train-only), then pool them;
    None while some fold is not done yet (another process has it)."""
    recipe = RECIPES[name]
    base = Path(opts.out) / name
    folds = sorted(Path(opts.folds).glob("fold*"))
    for fold in folds:
        work = base / fold.name
        if (work / "done").exists() or (opts.train_only and fold.name not in opts.train_only):
            continue
        work.mkdir(parents=True, exist_ok=True)
        checkpoint = fold_model(recipe, fold, work, opts)
        shutil.rmtree(work / "val", ignore_errors=True)
        (work / "eval.json").unlink(missing_ok=True)  # a fold trained again is scored again
        run([*YOLO3D, "predict", "--checkpoint", checkpoint, "--data", opts.data,
             "--split", fold / "val.txt", "--out", work / "val", "--device", "cpu"],
            work / "predict.log")
        fold_eval(work, fold, opts)  # so a --train-only run leaves its fold's figures
        (work / "done").touch()
    if not all((base / fold.name / "done").exists() for fold in folds):
        return None
    pooled = base / "oof"
    pooled.mkdir(parents=True, exist_ok=True)
    per_fold = []
    for fold in folds:
        for file in (base / fold.name / "val").glob("*.txt"):
            shutil.copy(file, pooled / file.name)
        per_fold.append(fold_eval(base / fold.name, fold, opts))
    every = base / "all.txt"
    every.write_text("".join((f / "val.txt").read_text() for f in folds))
    return {"pooled": evaluate(pooled, every, base / "oof_eval.json", opts),
            "folds": per_fold}


def ap(table: dict, cls: str, kind: str) -> float:
    return table.get(cls, {}).get(kind, {}).get("R40", {}).get("moderate", float("nan"))


def cell(row: dict, cls: str, kind: str) -> str:
    """'pooled (fold mean +- spread)' of one AP."""
    values = [ap(f, cls, kind) for f in row["folds"]]
    return (f"{ap(row['pooled'], cls, kind):.1f} ({statistics.mean(values):.1f} +- "
            f"{statistics.pstdev(values):.1f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "kitti_real"))
    parser.add_argument("--folds", default="runs/folds3",
                        help="yolo3d split's output folder (fold0, fold1, ...)")
    parser.add_argument("--out", default="runs/kfold")
    parser.add_argument("--epochs", type=int, default=8, help="for recipes that set none")
    parser.add_argument("--synthetic", default="runs/synth300",
                        help="synthetic frames for the recipes that mix them in (yolo3d synth "
                             "--out runs/synth300 --frames 300 --seed 100 --val-fraction 0.1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-only", nargs="+", metavar="FOLD",
                        help="train just these folds (fold0 ...), to share a recipe between "
                             "processes; the row is printed by a run that finds them all done")
    parser.add_argument("--detail", choices=list(RECIPES),
                        help="also every class and metric of this recipe")
    opts = parser.parse_args()
    rows = {name: recipe_row(name, opts) for name in opts.recipes}
    rows = {name: row for name, row in rows.items() if row is not None}
    Path(opts.out, "summary.json").write_text(json.dumps(rows, indent=1))
    head = " | ".join(f"{c[:3]} {k}" for c, k in SHOWN)
    print(f"strict, R40, moderate; pooled out-of-fold (fold mean +- spread)\n"
          f"| recipe | {head} |\n|---|" + "---:|" * len(SHOWN))
    for name, row in rows.items():
        print(f"| {name} | " + " | ".join(cell(row, c, k) for c, k in SHOWN) + " |")
    if opts.detail in rows:
        kinds = ("bbox", "bev", "3d", "aos")
        print(f"\n{opts.detail}, every class\n| class | " + " | ".join(kinds) + " |\n|---|"
              + "---:|" * len(kinds))
        for cls in ("Car", "Pedestrian", "Cyclist"):
            print(f"| {cls} | " + " | ".join(cell(rows[opts.detail], cls, k) for k in kinds)
                  + " |")


if __name__ == "__main__":
    main()
