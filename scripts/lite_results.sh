#!/usr/bin/env bash
# The lite results of the README (issue 12 §3-4): the held-out scenario of the README results at 640x480
# (seed 31: more boxes and panels, a nearer wall, faster rotation, a 64-line LiDAR) and a second held-out scenario
# (seed 41: few boxes, many panels, a far wall, larger translation, slow rotation, coarse textures, a 16-line
# LiDAR, a higher contrast threshold). Neither seed is ever trained on (training uses seeds >= 100 000).
# For mdes, histogram and voxelgrid: classical with every fusion, and lite in the paper's two protocols
# (pre-trained + fusion, retrained), with the LiDAR-offset sweep (3-100 ms) on mdes.
#   bash scripts/lite_results.sh [OUT]      # OUT=out/lite_results; outputs copied to docs/results/lite/
#   BACKBONES=lite bash scripts/lite_results.sh   # only lite (after new weights; classical does not change)
#   BACKBONES=lite_half bash scripts/lite_results.sh   # the half-width lite models
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/env.sh
OUT=${1:-out/lite_results}
mkdir -p "$OUT/bags"
common=(--width 640 --height 480 --focal-px 580 --baseline-m 0.6 --duration 2.0 --moving-s 1.0 --static-s 0.6
        --lidar-view-width-deg 120 --gt-offsets-ms 3 13 32 61 --quiet --force)
[ -f "$OUT/bags/heldout31/metadata.yaml" ] || python -m levstereo_core synth "$OUT/bags/heldout31" --seed 31 \
    "${common[@]}" --num-boxes 7 --num-panels 4 --wall-depth-m 9 --rotation-deg 6 --lidar-lines 64
[ -f "$OUT/bags/heldout41/metadata.yaml" ] || python -m levstereo_core synth "$OUT/bags/heldout41" --seed 41 \
    "${common[@]}" --num-boxes 3 --num-panels 6 --wall-depth-m 18 --translation-m 0.35 --rotation-deg 2 \
    --texture-size 128 --lidar-lines 16 --contrast-threshold 0.3
eval_args=(--num-events 500000 --seeds 42 --representations mdes histogram voxelgrid --offset-representation mdes
           --offsets-ms 3 13 32 61 100 --offset-methods baseline vsh bth bth_single --no-progress)
BACKBONES=${BACKBONES:-classical lite}
for scene in heldout31 heldout41; do  # two evaluations at a time (two cores)
  for backbone in $BACKBONES; do
    [ "$(jobs -rp | wc -l)" -ge 2 ] && wait -n
    width=()
    [ "$backbone" = lite_half ] && width=(--lite-width half)
    python -m levstereo_core eval "$OUT/bags/$scene" --backbone "${backbone%_half}" "${eval_args[@]}" "${width[@]}" \
        --out "$OUT/$scene/$backbone" > "$OUT/$scene.$backbone.log" 2>&1 &
  done
done
wait
mkdir -p docs/results/lite
for scene in heldout31 heldout41; do
  for backbone in $BACKBONES; do
    dst=docs/results/lite/$scene/$backbone
    mkdir -p "$dst"
    (cd "$OUT/$scene/$backbone" && find . \( -name '*.md' -o -name '*.csv' -o -name '*.json' -o -name 'offsets.png' \) \
        -exec cp --parents {} "$OLDPWD/$dst" \;)
  done
done
