#!/usr/bin/env bash
# Issue 26, item 2: off the floor on the 2-core CPU. One task family (fruit, familiar layouts): AMC (z_T -> z_M) and
# fine-tuned pi0.5 at matched budgets (tools/matched_budget.py: same updates, same samples), trained side by side,
# then closed loop on HELD-OUT layout seeds (TRIALS each, the same seeds for both) and on the recorded training
# layouts (replay), and the table with 95% intervals and the paired sign test (table.py). Run from the repo root:
#   bash experiments/closed_loop/fruit_cpu.sh            # W=/tmp/fruit_cpu SEED=0
# Knobs: EPISODES (fruit training layouts), STEPS_ZT, STEPS_ZM, TRIALS, SEED (training seed; the data stay the same),
# DART_SIGMA / DART_COPIES (DART copies of each training layout, sim.generate --dart-sigma; 0 = clean only), W, OUT,
# TRAIN_SET (extra --set arguments of all three trainings), CL_SET (of the closed-loop evaluations).
# The recipe (issue 26): absolute joint targets (the delta encoding compounds each chunk's error into the next one,
# experiments/closed_loop "tolerance"), the continuous state token and an EMA of the parameters (the sweep's fit).
# Steps already done (their output exists) are skipped, so a second call resumes; a second SEED reuses the data.
set -euo pipefail
EPISODES=${EPISODES:-8}
STEPS_ZT=${STEPS_ZT:-300}
STEPS_ZM=${STEPS_ZM:-3300}
TRIALS=${TRIALS:-20}
SEED=${SEED:-0}
DART_SIGMA=${DART_SIGMA:-0}
DART_COPIES=${DART_COPIES:-2}
W=${W:-/tmp/fruit_cpu}
OUT=${OUT:-$W/out_seed$SEED}
PY=${PYTHON:-python}
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu} PYTHONUNBUFFERED=1
D=$W/data
R=$W/seed$SEED
mkdir -p "$W" "$R" "$OUT"
t0=$SECONDS
log() { echo "[fruit_cpu $(date +%H:%M:%S) +$((SECONDS - t0))s] $*" | tee -a "$OUT/run.log"; }

if [[ ! -f $D/amc_norm_stats_abs.json ]]; then
  dart=()
  [[ $DART_SIGMA != 0 ]] && dart=(--dart-sigma "$DART_SIGMA" --dart-copies "$DART_COPIES")
  log "generate $EPISODES fruit training layouts ${dart[*]}"
  $PY -m amc_jax.sim.generate --task fruit --episodes "$EPISODES" --out "$D" --workers 2 --image-mode png --quiet \
    --overwrite "${dart[@]}" | tee -a "$OUT/run.log"
  $PY -m amc_jax.labels --dataset "$D" --robot builtin --no-progress > "$OUT/labels.log" 2>&1
  $PY tools/compute_norm_stats.py --dataset "$D" --no-progress >> "$OUT/run.log"
  $PY tools/compute_norm_stats.py --dataset "$D" --no-progress --action-mode absolute --out "$D/amc_norm_stats_abs.json" \
    >> "$OUT/run.log"
fi
# shellcheck disable=SC2206
COMMON=(--set seed="$SEED" --set progress=false --set data.num_workers=0 --set data.read_threads=1
        --set model.state_token=true --set ema_decay=0.99 --set data.action_mode=absolute
        --set data.norm_stats="$D/amc_norm_stats_abs.json" ${TRAIN_SET:-})
read -r S_PI BT_PI < <($PY tools/matched_budget.py --variant tiny --dataset "$D" --stage "zt=$STEPS_ZT" \
  --stage "zm=$STEPS_ZM")
log "budgets: AMC z_T $STEPS_ZT + z_M $STEPS_ZM updates (tiny batches); pi0.5 $S_PI updates at batch $BT_PI"
trained() { [[ -f $R/$1/.trained ]]; }
train() {  # NAME CONFIG ARGS [INIT]
  local name=$1 config=$2 args=$3 init=()
  [[ -n ${4:-} ]] && init=(--set "init_from=$R/$4")
  trained "$name" && return 0
  nice $PY -m amc_jax.train --config "configs/$config:tiny,dataset=$D,$args" --workdir "$R/$name" "${init[@]}" \
    "${COMMON[@]}" > "$OUT/train_$name.log" 2>&1 && touch "$R/$name/.trained"
  cp "$R/$name/loss_curves.png" "$OUT/loss_$name.png" 2>/dev/null || true
}
# the two policies train at once, one core each
( train zt zt.py "steps=$STEPS_ZT" && train zm zm.py "steps=$STEPS_ZM" zt ) &
amc=$!
train pi05 baseline_pi05.py "steps=$S_PI,batch=$BT_PI" &
pi=$!
wait $amc || { log "AMC training failed: $OUT/train_z*.log"; exit 1; }
wait $pi || { log "pi0.5 training failed: $OUT/train_pi05.log"; exit 1; }
log "trained: $(tail -n 1 "$OUT/train_zm.log" | cut -c1-150) | $(tail -n 1 "$OUT/train_pi05.log" | cut -c1-150)"
evaluate() {  # NAME LAYOUTS TRIALS
  local out=$OUT/cl_$1_$2
  [[ -f $out/records.jsonl.gz ]] && return 0
  # shellcheck disable=SC2086
  $PY -m amc_jax.eval --protocol closed_loop --checkpoint "$R/$1" --dataset "$D" --out "$out" \
    --set closed_loop.tasks=fruit, --set closed_loop.trials="$3" --set closed_loop.layouts="$2" \
    --set closed_loop.workers=2 --set closed_loop_force=false ${CL_SET:-} > "$OUT/cl_$1_$2.log" 2>&1
}
for name in zm pi05; do
  evaluate "$name" heldout "$TRIALS"
  evaluate "$name" replay "$EPISODES"
  log "$name: held-out $(grep -h '^| fruit' "$OUT/cl_${name}_heldout/closed_loop.md") replay $(grep -h '^| fruit' "$OUT/cl_${name}_replay/closed_loop.md")"
done
$PY experiments/closed_loop/table.py --amc "$OUT/cl_zm_heldout" --pi05 "$OUT/cl_pi05_heldout" \
  --amc-replay "$OUT/cl_zm_replay" --pi05-replay "$OUT/cl_pi05_replay" --out "$OUT/table.md" | tee -a "$OUT/run.log"
log "done in $((SECONDS - t0)) s"
