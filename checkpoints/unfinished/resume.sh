#!/usr/bin/env bash
# Two runs stopped at epoch 9 of 48 (342 of 1,824 steps) when a session ended (2026-12-25),
# committed so that the next one continues them instead of starting again:
#   stride4_long/foldN  the three folds of benchmarks/real_kfold.py's `stride4_long` recipe (the
#                       stride-4 row at 4x its steps), for the model card's ablation;
#   final_4x            the same recipe on all 92 frames: checkpoints/default_fast/train.sh with
#                       --epochs 48, the model to ship if the k-fold says 4x beats 2x.
# This copies them into runs/ and resumes all four side by side in the background, one thread
# each, niced (about 2 hours 10 minutes on a 2-core Zen 5 EPYC for what is left); rerun it
# after a stop too: what is already in runs/ is kept, and every run resumes from there. The
# last fold to finish prints the k-fold row; compare it with stride4_2x's
# (benchmarks/results/real_kfold_summary.json) before exporting runs/final_4x/last.pt.
set -euo pipefail
cd "$(dirname "$0")/../.."
U=checkpoints/unfinished
mkdir -p runs/kfold/stride4_long runs/final_4x
[ -d runs/folds3 ] || cp -r benchmarks/results/real_folds3 runs/folds3
# Made here, before anything starts in the background, so that no two runs make it at once.
[ -d runs/synth300 ] || yolo3d synth --out runs/synth300 --frames 300 --seed 100 --val-fraction 0.1
for f in 0 1 2; do [ -f runs/kfold/stride4_long/fold$f/last.pt ] || cp -r $U/stride4_long/fold$f runs/kfold/stride4_long/; done
[ -f runs/final_4x/last.pt ] || cp $U/final_4x/* runs/final_4x/
for f in 0 1 2; do
  OMP_NUM_THREADS=1 nohup nice -n 10 python benchmarks/real_kfold.py --recipes stride4_long --train-only fold$f \
    > runs/kfold/stride4_long_f$f.log 2>&1 &
done
RUN=runs/final_4x EPOCHS=48 EXPORT=0 nohup checkpoints/default_fast/train.sh > runs/final_4x/train.out 2>&1 &
