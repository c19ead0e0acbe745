#!/usr/bin/env bash
# The whole recipe of the shipped lite weights (levstereo_core/models/lite/), in the order they were made:
#   1. scripts/train_models.sh: every model with a first, short budget (baselines from seeded init, BTH / VSH
#      fine-tuned from them);
#   2. scripts/finetune_models.sh, four times: the mdes baseline and BTH models (24 epochs); the mdes VSH model
#      from the mdes baseline, and the voxel-grid baseline from the mdes baseline (24 epochs: from seeded init
#      the voxel-grid network learns nothing, docs/training.md); the voxel-grid BTH and VSH models from that
#      baseline (16 epochs); the histogram baseline and BTH models (16 epochs);
#   3. three more times, into a second OUT (a model trained again starts a new run there instead of resuming its
#      finished one): the histogram VSH model from the histogram baseline and the mdes BTH model (24 epochs); the
#      voxel-grid BTH and VSH models (24 epochs); the mdes VSH and histogram BTH models (16 epochs);
#   4. once more, into a third OUT: the mdes BTH and VSH models (32 epochs);
#   5. into a fourth OUT: the mdes BTH and VSH models (12 epochs), shipping their final weights (SHIP=final);
#   6. into a fifth OUT: the histogram VSH and BTH models (24 epochs), shipping their final weights;
#   7. into a sixth OUT: the voxel-grid BTH and VSH models (16 epochs), shipping their final weights.
#   8. the half-width mdes models (WIDTH=half, docs/lite.md): into a seventh OUT the BTH and VSH models, each from
#      the full-width model narrowed (16 epochs), then the baseline likewise (16 epochs; three training processes
#      at once need more than this machine's 24 GiB); then into an eighth OUT the BTH and VSH models again, each
#      from its own half-width weights (16 epochs), shipping final weights.
#   9. the half-width histogram and voxel-grid models, the same way, two runs at a time, each pair into an OUT of
#      its own: the histogram BTH and VSH models from the full-width models narrowed (16 epochs), then the
#      voxel-grid ones, then the two baselines; then the BTH and VSH models of each again from their own
#      half-width weights (16 epochs), shipping final weights.
#  10. into an OUT of its own: the full-width mdes BTH and VSH models again, each from its own weights (40 epochs),
#      shipping final weights (the half-width models of step 8 were narrowed from the earlier ones).
# Steps 2-4 replace a shipped model only when its validation 1PE is lower (scripts/ship_models.py --merge), steps
# 5-10 always (--final: the validation set is too small to pick an epoch, docs/training.md). Every step resumes
# when rerun. Measured here, step by step (docs/training.md): simulation about 25 min, train_models.sh 26 min, the
# first four finetune steps 35, 40, 24 and 18 min, the next three 38, 44 and 24 min, then 65, 19, 30 and 25 min of
# wall time, step 8 85 min (two of its epochs slowed by swapping; without, about 50 min), step 9 88 min and step
# 10 64 min; about 10.5 h in all on 2 cores.
#
#   bash scripts/remake_models.sh
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/train_models.sh
bash scripts/finetune_models.sh
MODELS="mdes_vsh=mdes_baseline voxelgrid_baseline=mdes_baseline" bash scripts/finetune_models.sh
MODELS="voxelgrid_bth=voxelgrid_baseline voxelgrid_vsh=voxelgrid_baseline" EPOCHS=16 bash scripts/finetune_models.sh
MODELS="histogram_baseline histogram_bth" EPOCHS=16 bash scripts/finetune_models.sh
again=(env OUT=out/finetune_models_round2 DATA=out/finetune_models/data)
"${again[@]}" MODELS="histogram_vsh=histogram_baseline mdes_bth" bash scripts/finetune_models.sh
"${again[@]}" MODELS="voxelgrid_bth voxelgrid_vsh" bash scripts/finetune_models.sh
"${again[@]}" MODELS="mdes_vsh histogram_bth" EPOCHS=16 bash scripts/finetune_models.sh
round3=(env OUT=out/finetune_models_round3 DATA=out/finetune_models/data)
"${round3[@]}" MODELS="mdes_bth mdes_vsh" EPOCHS=32 bash scripts/finetune_models.sh
round4=(env OUT=out/finetune_models_round4 DATA=out/finetune_models/data SHIP=final)
"${round4[@]}" MODELS="mdes_bth mdes_vsh" EPOCHS=12 bash scripts/finetune_models.sh
round5=(env OUT=out/finetune_models_round5 DATA=out/finetune_models/data SHIP=final)
"${round5[@]}" MODELS="histogram_vsh histogram_bth" EPOCHS=24 bash scripts/finetune_models.sh
round6=(env OUT=out/finetune_models_round6 DATA=out/finetune_models/data SHIP=final)
"${round6[@]}" MODELS="voxelgrid_bth voxelgrid_vsh" EPOCHS=16 bash scripts/finetune_models.sh
half=(env OUT=out/finetune_half DATA=out/finetune_models/data SHIP=final WIDTH=half EPOCHS=16)
"${half[@]}" MODELS="mdes_bth mdes_vsh" bash scripts/finetune_models.sh
"${half[@]}" MODELS="mdes_baseline" bash scripts/finetune_models.sh
half2=(env OUT=out/finetune_half_round2 DATA=out/finetune_models/data SHIP=final WIDTH=half EPOCHS=16)
"${half2[@]}" MODELS="mdes_bth" bash scripts/finetune_models.sh
"${half2[@]}" MODELS="mdes_vsh" bash scripts/finetune_models.sh
"${half[@]}" OUT=out/finetune_half_histogram MODELS="histogram_bth histogram_vsh" bash scripts/finetune_models.sh
"${half[@]}" OUT=out/finetune_half_voxelgrid MODELS="voxelgrid_bth voxelgrid_vsh" bash scripts/finetune_models.sh
"${half[@]}" OUT=out/finetune_half_baselines MODELS="histogram_baseline voxelgrid_baseline" \
    bash scripts/finetune_models.sh
"${half[@]}" OUT=out/finetune_half_round2_histogram MODELS="histogram_bth histogram_vsh" bash scripts/finetune_models.sh
"${half[@]}" OUT=out/finetune_half_round2_voxelgrid MODELS="voxelgrid_bth voxelgrid_vsh" bash scripts/finetune_models.sh
round7=(env OUT=out/finetune8 DATA=out/finetune_models/data SHIP=final)
"${round7[@]}" MODELS="mdes_bth mdes_vsh" EPOCHS=40 bash scripts/finetune_models.sh
