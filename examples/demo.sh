#!/usr/bin/env bash
# make demo: nfvo on the bundled real sample (20 TartanAir P000 validation frames at 320x240).
set -euo pipefail
cd "$(dirname "$0")/.."
NFVO=.venv/bin/nfvo
SAMPLE=examples/tartanair_p000_val

OUT=demo_out
mkdir -p "$OUT"

$NFVO info "$SAMPLE"
# Until `nfvo track` lands, the trajectory comes from the OpenCV monocular VO peer (benchmarks/opencv_vo.py).
.venv/bin/python benchmarks/opencv_vo.py "$SAMPLE" --out "$OUT/opencv_vo.txt"
$NFVO eval "$OUT/opencv_vo.txt" "$SAMPLE/pose_left.txt" --plot "$OUT/opencv_vo_eval.png"
echo
echo "demo: trajectory $OUT/opencv_vo.txt, evaluation plot $OUT/opencv_vo_eval.png"
