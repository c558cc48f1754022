#!/usr/bin/env bash
# The shipped model (docs/MODEL_CARD.md): the synthetic-only model fine-tuned on all 92 real
# KITTI frames of ../shared/kitti_real with 300 synthetic frames mixed into every batch (half
# and half), ground-truth sampling, direction bins, heights from the road and a 3DNet without
# the fast preset's last pool (output stride 4; recipe.json): the 'stride4_2x' recipe of
# benchmarks/real_kfold.py, 24 epochs of 38 steps (912). The exact commands of the committed run
# (made in runs/final_2x of a clone, 2026-12-25, niced, one thread, beside the recipe's three
# k-fold runs: 87 minutes); rerun it after a stop and --resume continues where it stopped.
# RUN, EPOCHS and EXPORT=0 (no export) train the same recipe elsewhere, longer or shorter
# (checkpoints/unfinished/resume.sh); unset, they are the committed run's.
set -euo pipefail
cd "$(dirname "$0")/../.."
R=${RUN:-runs/default_fast}
mkdir -p $R
[ -d runs/synth300 ] || yolo3d synth --out runs/synth300 --frames 300 --seed 100 --val-fraction 0.1
[ -f $R/gt_database.npz ] || yolo3d gt-database --data ../shared/kitti_real --split trainval --out $R/gt_database.npz
[ -f $R/last.pt ] && RESUME=--resume || RESUME=
OMP_NUM_THREADS=1 nice -n 19 yolo3d train --data ../shared/kitti_real --train-split trainval \
  --data runs/synth300 --train-split train --mix 0.5 0.5 --steps-per-epoch 38 \
  --val-data ../shared/kitti_real --val-split trainval --max-val-frames 0 --val-every 1000 \
  --init checkpoints/synthetic_fast/last.pt --gt-database $R/gt_database.npz \
  --config checkpoints/default_fast/recipe.json --epochs "${EPOCHS:-24}" --seed 0 --out $R --quiet $RESUME
[ "${EXPORT:-1}" = 0 ] || yolo3d export --checkpoint $R/last.pt --out server/bundles/default --name default-fast
