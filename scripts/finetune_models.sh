#!/usr/bin/env bash
# Trains shipped lite models further: the first budget of scripts/train_models.sh was a few hundred steps per
# model. Each model of MODELS (default: the mdes baseline and the mdes model retrained with BTH) continues from
# shipped weights, all side by side (one process and one torch thread each): EPOCHS epochs (each the whole set,
# 142 steps, or at most STEPS), cosine from LR, on the training recordings 100000-100029 of train_models.sh
# (validation 100100-100101, the same as the shipped models'). A model is written NAME (it starts from its own
# shipped weights) or NAME=INIT (it starts from the shipped model INIT, e.g. voxelgrid_baseline=mdes_baseline:
# the two representations have 12 channels each). Then scripts/ship_models.py --merge replaces a shipped model
# only if its run's best validation 1PE is lower, and keeps every other model's provenance.
#
#   bash scripts/finetune_models.sh                                   # OUT=out/finetune_models; rerun to resume
#   MODELS="mdes_vsh=mdes_baseline voxelgrid_baseline=mdes_baseline" bash scripts/finetune_models.sh
#
# SHIP=final ships every run's final weights (scripts/ship_models.py --final) instead of its best validation epoch,
# replacing the shipped model. WIDTH=half trains the half-width network (--lite-width half): each run is named
# NAME_half, starts from NAME_half if shipped, else from the full-width INIT narrowed to half width, and ships as
# NAME_half.pth.
# Seeded like train_models.sh. Measured times are in docs/training.md. Each run holds about 7 GB of memory: on a
# 24 GiB machine, give MODELS at most two at a time.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/env.sh
OUT=${OUT:-out/finetune_models}
DATA=${DATA:-$OUT/data}
mkdir -p "$OUT"
MODELS=${MODELS:-mdes_baseline mdes_bth}
command="MODELS=\"$MODELS\""  # the command as run, for the provenance: MODELS and the settings given to it
for name in EPOCHS STEPS LR SHIP WIDTH; do
  if [ -n "${!name:-}" ]; then command+=" $name=${!name}"; fi
done
EPOCHS=${EPOCHS:-24}
STEPS=${STEPS:-300}
LR=${LR:-5e-4}
WIDTH=${WIDTH:-full}
suffix=$([ "$WIDTH" = full ] || echo "_$WIDTH")
SHIPPED=levstereo_core/models/lite

python scripts/make_training_data.py "$DATA" --seeds 100000:100030 --seeds 100100:100102 --jobs "${JOBS:-2}"
train=()
for seed in $(seq 100000 100029); do train+=("$DATA/seed$seed"); done
pids=()
for model in $MODELS; do
  name=${model%%=*} init=${model#*=}
  rep=${name%_*} variant=${name##*_}
  fusion=$([ "$variant" = baseline ] && echo none || echo "$variant")
  out=$OUT/runs/$name$suffix resume=() transfer=()
  [ -f "$out/last.pth" ] && resume=(--resume)
  [ "${init%_*}" != "$rep" ] && transfer=(--init-other-representation)
  [ -f "$SHIPPED/$init$suffix.pth" ] && init=$init$suffix  # a shipped model of this width, else narrowed
  echo "[finetune_models] $(date -u +%H:%M:%S) $name$suffix from $init" >&2
  python -m levstereo_core train "${train[@]}" --backbone lite --representation "$rep" --fusion "$fusion" \
      --init-checkpoint "$SHIPPED/$init.pth" --lite-width "$WIDTH" --epochs "$EPOCHS" --cycle-epochs "$EPOCHS" \
      --max-steps-per-epoch "$STEPS" --lr "$LR" --crop 240x320 --batch-size 4 --threads 1 --workers 1 \
      --no-progress --schedule-unit step --warmup-epochs 0.1 --keep-checkpoints 2 --log-every 20 --seed 43 \
      --val "$DATA/seed100100" "$DATA/seed100101" --out "$out" "${transfer[@]}" "${resume[@]}" > "$OUT/$name$suffix.log" 2>&1 &
  pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid"; done
ship=(); [ "${SHIP:-best}" = final ] && ship=(--final)
python scripts/ship_models.py "$OUT/runs" "$SHIPPED" --merge "${ship[@]}" --command "$command bash scripts/finetune_models.sh"
