#!/usr/bin/env bash
# The README's picture: detections of the shipped night-deploy stack on one night and one day
# test still, per mode (RGB | X halves). W: an `rgbx demo` work folder (its world and zoo copy).
# Usage: bash docs/img/make.sh W
set -euo pipefail
W=$1
out=$(mktemp -d)
rgbx viz --models "$W/zoo/demo-deploy-night" --data "$W/world" --out "$out" --scenes night,day --frames 2 \
  --modes rgb,x,agnostic,late
python -c "import cv2, sys; im = cv2.imread(sys.argv[1]); cv2.imwrite(sys.argv[2], im, [cv2.IMWRITE_JPEG_QUALITY, 85])" \
  "$out/detections.png" "$(dirname "$0")/detections.jpg"
rm -rf "$out"
