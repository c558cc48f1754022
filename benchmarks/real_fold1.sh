#!/usr/bin/env bash
# Fold 1 of the real frames (split by drive): the shipped model, a plain fine-tune on real
# frames, and the fine-tune with synthetic frames mixed in, ground-truth sampling and
# direction bins. Same starting weights, same number of real frames seen.
set -euxo pipefail
cd "$(dirname "$0")/.."
Y=".venv/bin/yolo3d"
REAL=../shared/kitti_real
INIT=checkpoints/synthetic_fast/last.pt
$Y split --data $REAL --folds 5 --seed 0 --out runs/folds
F=runs/folds/fold1
[ -d runs/synth300 ] || $Y synth --out runs/synth300 --frames 300 --seed 100 --val-fraction 0.1
$Y gt-database --data $REAL --split $F/train.txt --out $F/gt_database.npz
evaluate() {  # checkpoint, name
  $Y predict --checkpoint "$1" --data $REAL --split $F/val.txt --out runs/$2/val --device cpu
  $Y eval --gt $REAL --pred runs/$2/val --split $F/val.txt --json runs/$2/eval.json > runs/$2/eval.txt
}
mkdir -p runs/b0 && evaluate $INIT b0
[ -f runs/r1/last.pt ] && R1=--resume || R1=
$Y train --data $REAL --train-split $F/train.txt --val-split $F/val.txt --init $INIT \
    --epochs 10 --out runs/r1 --quiet $R1
evaluate runs/r1/last.pt r1
echo '{"direction_bins": 2, "train": {"gt_paste": [10, 8, 8]}}' > runs/r2.json
[ -f runs/r2/last.pt ] && R2=--resume || R2=
$Y train --data runs/synth300 --data $REAL --train-split train --train-split $F/train.txt \
    --mix 0.5 0.5 --steps-per-epoch 38 --val-data $REAL --val-split $F/val.txt \
    --val-data runs/synth300 --val-split val --gt-database $F/gt_database.npz \
    --config runs/r2.json --init $INIT --epochs 10 --out runs/r2 --quiet $R2
evaluate runs/r2/last.pt r2
echo finished
