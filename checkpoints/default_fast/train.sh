#!/usr/bin/env bash
# The shipped model (docs/MODEL_CARD.md): the synthetic-only model fine-tuned on all 92 real
# KITTI frames of ../shared/kitti_real, with ground-truth sampling, direction bins and heights
# from the road (recipe.json), 8 epochs. The exact commands of the committed run (made from
# runs/final of a clone, 2026-12-17); --resume continues it where it stopped.
set -euo pipefail
cd "$(dirname "$0")/../.."
R=runs/default_fast
mkdir -p $R
yolo3d gt-database --data ../shared/kitti_real --split trainval --out $R/gt_database.npz
[ -f $R/last.pt ] && RESUME=--resume || RESUME=
OMP_NUM_THREADS=1 nice -n 10 yolo3d train --data ../shared/kitti_real --train-split trainval \
  --val-split trainval --max-val-frames 0 --val-every 1000 \
  --init checkpoints/synthetic_fast/last.pt --gt-database $R/gt_database.npz \
  --config checkpoints/default_fast/recipe.json --epochs 8 --seed 0 --out $R --quiet $RESUME
yolo3d export --checkpoint $R/last.pt --out server/bundles/default --name default-fast
