#!/usr/bin/env bash
# The README's results: the synthetic benchmark with the classical backbone (issue 7 §3).
#   - three recordings of the default scene family (simulator seeds 11, 12, 13) and one held-out scenario
#     nothing was tuned on (seed 31: more
#     boxes and panels, a nearer wall, faster rotation, a 64-line LiDAR),
#   - seven representations (all but concentration, see below) x baseline / guided / vsh / bth / bth_single,
#   - the LiDAR-offset sweep (3, 13, 32, 61, 100 ms) on MDES.
# Outputs under out/results/{bags,tuning,heldout}. Takes tens of minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/env.sh
OUT=${1:-out/results}
mkdir -p "$OUT/bags"
common=(--width 320 --height 240 --focal-px 290 --baseline-m 0.6 --duration 2.0 --moving-s 1.0 --static-s 0.6
        --lidar-view-width-deg 120 --gt-offsets-ms 3 13 32 61 --quiet --force)
[ -d "$OUT/bags/heldout31" ] && [ -z "${REGENERATE:-}" ] || {
python -m levstereo_core synth "$OUT/bags/seed11" --seed 11 "${common[@]}"
python -m levstereo_core synth "$OUT/bags/seed12" --seed 12 "${common[@]}"
python -m levstereo_core synth "$OUT/bags/seed13" --seed 13 "${common[@]}"
python -m levstereo_core synth "$OUT/bags/heldout31" --seed 31 "${common[@]}" --num-boxes 7 --num-panels 4 \
    --wall-depth-m 9 --rotation-deg 6 --lidar-lines 64
}
# 125 000 events at 320x240 = the paper's 500 000 at 640x480 (same events per pixel). The two evaluations run
# side by side (one per core).
# Concentration is left out: its ConcentrationNet is learned, and untrained (no published weights here) it is a
# random projection that the classical matcher cannot be judged on; it also costs seconds per frame on the CPU.
eval_args=(--backbone classical --num-events 125000 --seeds 42 --offset-representation mdes
           --representations histogram mdes voxelgrid tore timesurface ergo12 tencode)
python -m levstereo_core eval "$OUT/bags/seed11" "$OUT/bags/seed12" "$OUT/bags/seed13" "${eval_args[@]}" \
    --offsets-ms 3 13 32 61 100 --out "$OUT/tuning" 2> "$OUT/tuning.log" &
python -m levstereo_core eval "$OUT/bags/heldout31" "${eval_args[@]}" --offsets-ms 3 13 32 61 100 \
    --out "$OUT/heldout" 2> "$OUT/heldout.log" &
wait
