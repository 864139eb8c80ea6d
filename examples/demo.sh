#!/usr/bin/env bash
# make demo: nfvo's main job on the bundled real sample (20 TartanAir P000 validation frames at 320x240).
set -euo pipefail
cd "$(dirname "$0")/.."
NFVO=.venv/bin/nfvo
SAMPLE=examples/tartanair_p000_val
OUT=demo_out
mkdir -p "$OUT"

$NFVO info "$SAMPLE"
$NFVO track "$SAMPLE" --out "$OUT/traj.txt"
$NFVO eval "$OUT/traj.txt" "$SAMPLE/pose_left.txt" --plot "$OUT/eval.png"
# The peer a user would otherwise write (OpenCV 5-point VO), scored the same way, for comparison.
.venv/bin/python benchmarks/opencv_vo.py "$SAMPLE" --out "$OUT/opencv_vo.txt"
$NFVO eval "$OUT/opencv_vo.txt" "$SAMPLE/pose_left.txt" --plot "$OUT/opencv_vo_eval.png"
echo
echo "demo: nfvo trajectory $OUT/traj.txt (TUM), its evaluation plot $OUT/eval.png;"
echo "      the OpenCV peer's $OUT/opencv_vo.txt and $OUT/opencv_vo_eval.png"
