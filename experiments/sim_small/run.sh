#!/usr/bin/env bash
# One-command simulation reproduction: generate the built-in dataset, label it, train
# z_T -> z_M -> B1 -> B2 and run the evaluation protocols, writing tables/PNGs under $OUT.
#
#   VARIANT=small EPISODES=16 STEPS=400 WORKERS=14 OUT=/tmp/out bash experiments/sim_small/run.sh   # H100, < 10 min
#   VARIANT=tiny EPISODES=2 STEPS=4 WORKERS=2 OUT=/tmp/out bash experiments/sim_small/run.sh        # CPU smoke run
#
# Each phase has its own time limit (LIMIT_* seconds) so a slow phase cannot eat the whole budget of a
# 10-minute GPU command; whatever finished is packed into $OUT/results.tgz.
set -uo pipefail
VARIANT=${VARIANT:-small}
EPISODES=${EPISODES:-16}
STEPS=${STEPS:-400}
WORKERS=${WORKERS:-8}
TRIALS=${TRIALS:-5}
CLUSTERS=${CLUSTERS:-40}
OUT=${OUT:-/tmp/amc_out}
W=${WORKDIR:-/tmp/amc_sim_$VARIANT}
D=$W/data
PY=${PYTHON:-python3}
mkdir -p "$OUT" "$W"
RES=${RESULTS:-$W/results}  # everything lands here; packed into $OUT/results.tgz on exit (the device tool returns few files)
mkdir -p "$RES"
pack() { tar czf "$OUT/results.tgz" -C "$RES" . 2>/dev/null; cp "$RES/run.log" "$OUT/run.log" 2>/dev/null; }
trap pack EXIT
trap 'pack; exit 143' TERM INT
BUDGET=${BUDGET:-100000}  # seconds for the whole run; each phase gets at most what is left minus a margin
export PYTHONUNBUFFERED=1
log() { echo "[run.sh $(date +%H:%M:%S)] $*" | tee -a "$RES/run.log"; }
phase() {  # phase NAME LIMIT cmd...
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS left=$((BUDGET - SECONDS - 10))
  (( left < limit )) && limit=$left
  if (( limit <= 5 )); then log "skip $name: budget spent"; return 124; fi
  log "start $name (limit ${limit}s)"
  timeout "$limit" "$@" > "$RES/$name.log" 2>&1
  local rc=$?
  log "end $name rc=$rc in $((SECONDS - t0))s"
  tail -n 3 "$RES/$name.log" | sed 's/^/    /' | tee -a "$RES/run.log"
  return $rc
}

phase generate "${LIMIT_GEN:-150}" $PY -m amc_jax.sim.generate --task all --episodes "$EPISODES" --split both \
  --ood-episodes "$(( (EPISODES + 3) / 4 ))" --out "$D" --workers "$WORKERS" --image-mode png --overwrite --quiet || exit 1
phase labels "${LIMIT_LABELS:-90}" $PY -m amc_jax.labels --dataset "$D" --robot builtin --no-progress || exit 1
phase norm "${LIMIT_NORM:-60}" $PY tools/compute_norm_stats.py --dataset "$D" || exit 1

prev=""
for stage in zt zm b1 b2; do
  init=()
  [[ -n $prev ]] && init=(--set "init_from=$W/$prev")
  phase "train_$stage" "${LIMIT_TRAIN:-110}" $PY -m amc_jax.train --config "configs/$stage.py:$VARIANT,dataset=$D,steps=$STEPS" \
    --workdir "$W/$stage" "${init[@]}" --set progress=false --set data.num_workers="${DATA_WORKERS:-6}" || exit 1
  cp "$W/$stage/loss_curves.png" "$RES/loss_$stage.png" 2>/dev/null
  if [[ $stage == zm ]]; then
    phase eval_steering "${LIMIT_EVAL:-120}" $PY -m amc_jax.eval --protocol steering --checkpoint "$W/zm" --dataset "$D" \
      --out "$RES/steering" --set steering.num_clusters="$CLUSTERS"
    phase eval_latent "${LIMIT_EVAL:-120}" $PY -m amc_jax.eval --protocol latent --checkpoint "$W/zm" --dataset "$D" \
      --out "$RES/latent" --set latent_samples=400
  fi
  prev=$stage
done
phase eval_force "${LIMIT_EVAL:-120}" $PY -m amc_jax.eval --protocol force --checkpoint "$W/b2" --dataset "$D" \
  --out "$RES/force" --set force_examples=40
phase eval_closed_loop "${LIMIT_CL:-150}" $PY -m amc_jax.eval --protocol closed_loop --checkpoint "$W/b2" --dataset "$D" \
  --out "$RES/closed_loop" --set closed_loop.trials="$TRIALS"
log "done"
