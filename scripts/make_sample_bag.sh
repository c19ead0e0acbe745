#!/usr/bin/env bash
# Regenerate the sample bag bags/sample bit for bit (or write it to $1 instead).
#
# 4 s of a 320x240 stereo event pair (f = 290 px: the field of view of DSEC's 640x480 at 580 px; b = 0.6 m)
# moving for 1.5 s, static for 1 s, moving again, with a 16-line LiDAR (VLP-16 pattern, 10 Hz, 120 degree
# forward crop), ground-truth disparity at 10 Hz, evt3 packets, mcap with zstd chunks.
# Reproducible: the simulator is seeded, and the bag holds no wall-clock time or host name.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-bags/sample}"
exec .venv/bin/python -m levstereo_core synth "$out" --force --quiet \
    --seed 1 --duration 4.0 --width 320 --height 240 --focal-px 290 --baseline-m 0.6 \
    --moving-s 1.5 --static-s 1.0 \
    --lidar-lines 16 --lidar-view-width-deg 120 \
    --storage mcap --encoding evt3
