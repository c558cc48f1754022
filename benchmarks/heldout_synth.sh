#!/usr/bin/env bash
# The model card's "held-out synthetic frames": 100 frames of seed 2000 (the synthetic world
# the start was validated on, never trained on) through `yolo3d predict` and `yolo3d eval`.
#
#   benchmarks/heldout_synth.sh OUT                                  # the shipped bundle
#   benchmarks/heldout_synth.sh OUT --model BUNDLE | --checkpoint CKPT.pt
#
# Makes runs/synth_val2000 once, writes OUT/ (result files) and OUT.json (every AP), and prints
# the strict R40 moderate row: Car bbox / BEV / 3D / AOS, Pedestrian BEV / 3D, Cyclist BEV / 3D.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: benchmarks/heldout_synth.sh OUT [--model BUNDLE | --checkpoint CKPT]}
shift
val=runs/synth_val2000
[ -d $val ] || yolo3d synth --out $val --frames 100 --seed 2000 --val-fraction 1
yolo3d predict --data $val --split val --out "$out" "$@" 2>/dev/null
yolo3d eval --gt $val --pred "$out" --split val --json "$out.json" >/dev/null
python - "$out.json" <<'PY'
import json, sys
ap = json.load(open(sys.argv[1]))["ap"]["strict"]
m = lambda c, k: f"{ap[c][k]['R40']['moderate']:.1f}"
print(" / ".join(m("Car", k) for k in ("bbox", "bev", "3d", "aos")), "|",
      m("Pedestrian", "bev"), "/", m("Pedestrian", "3d"), "|", m("Cyclist", "bev"), "/", m("Cyclist", "3d"))
PY
