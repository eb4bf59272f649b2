#!/usr/bin/env bash
# One-command simulation tier: generate the built-in dataset (train / ood / held-out splits), label it, train AMC
# (z_T -> z_M -> B1 -> B2) and the four baselines at matched budgets, run every protocol, and (with TIER set) file
# the records and the tables rebuilt from them into experiments/*/results/$TIER/.
#
#   PIPELINE=all VARIANT=tiny EPISODES=8 STEPS=250 WORKERS=2 DATA_WORKERS=0 TIER=tiny_cpu \
#     MACHINE="2-core CPU, tiny variant" bash experiments/sim_small/run.sh          # the whole CPU tier
#   PIPELINE=amc VARIANT=small ... OUT=$OUT bash experiments/sim_small/run.sh        # one GPU call: AMC only
#   PIPELINE=baselines REUSE_DATA=1 ... bash experiments/sim_small/run.sh           # the baselines (same data)
#
# PIPELINE: amc | baselines | all. Matched budgets (issue 17): each baseline run trains as many updates and samples
# (batch x steps) as the AMC checkpoint it is compared with, planned from the AMC stage configs by
# tools/matched_budget.py (so it also holds when the baselines run on another machine than AMC):
#   steering, force-free closed loop    vs AMC z_M (z_T + z_M): pi0.5, RSS, LA4VLA-style (la = z_T's, vla = z_M's)
#   contact closed loop                 vs AMC + Force (B2: z_T + z_M + B1 + B2): ForceVLA (one run), and pi0.5
#                                       continued from its z_T + z_M run by B1 + B2's budget (pi05_long)
# Every table prints the budget each checkpoint actually got (a run cut short by its time limit is marked *).
# AMC evaluations: steering (and its oracle-coordinate diagnostic) and latent on z_M; closed loop force-free on z_M (the paper's force-free recipe; all four
# tasks); AMC + Force on B2 (plug, vase); the route-disabled ablation on B2 (plug, vase); force ablation on B2.
# Latent and force read the held-out split (HELDOUT episodes per task family, atomic 4x), which training never reads.
#
# Knobs: VARIANT EPISODES HELDOUT STEPS (STEPS_ZT STEPS_ZM STEPS_B1 STEPS_B2 per stage) TRAIN_SET="k=v ..." (every
# training run, both sides) WORKERS DATA_WORKERS TRIALS CLUSTERS LATENT_PER_KIND MECH_PER_DOMAIN FORCE_EXAMPLES
# CL_MAX_STEPS (closed-loop trial length cap, for smoke runs);
# BASELINES="pi05 rss la4vla forcevla"; time limits in seconds: BUDGET (whole run), LIMIT_GEN, LIMIT_LABELS,
# LIMIT_TRAIN (per STEPS x z_M-batch of samples; longer baseline runs get proportionally more), LIMIT_EVAL, LIMIT_CL;
# REUSE_DATA=1 keeps $WORKDIR/data. Results land in $RESULTS (default $WORKDIR/results), packed into
# $OUT/results.tgz on exit; TIER (+ MACHINE, NOTE) files them with collect.py at the end.
set -uo pipefail
VARIANT=${VARIANT:-small}
PIPELINE=${PIPELINE:-amc}
BASELINES=${BASELINES:-pi05 rss la4vla forcevla}
read -ra TRAIN_SET <<< "${TRAIN_SET:-}"
SETS=("${TRAIN_SET[@]/#/--set=}")
EPISODES=${EPISODES:-16}
HELDOUT=${HELDOUT:-$(( (EPISODES + 3) / 4 ))}
STEPS=${STEPS:-400}
STEPS_ZT=${STEPS_ZT:-$STEPS}
STEPS_ZM=${STEPS_ZM:-$STEPS}
STEPS_B1=${STEPS_B1:-$STEPS}
STEPS_B2=${STEPS_B2:-$STEPS}
WORKERS=${WORKERS:-8}
TRIALS=${TRIALS:-5}
CLUSTERS=${CLUSTERS:-40}
OUT=${OUT:-/tmp/amc_out}
W=${WORKDIR:-/tmp/amc_sim_$VARIANT}
D=$W/data
PY=${PYTHON:-python3}
mkdir -p "$OUT" "$W"
RES=${RESULTS:-$W/results}
mkdir -p "$RES"
pack() { tar czf "$OUT/results.tgz" -C "$RES" . 2>/dev/null; cp "$RES/run.log" "$OUT/run.log" 2>/dev/null; }
trap pack EXIT
trap 'pack; exit 143' TERM INT
BUDGET=${BUDGET:-100000}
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
log "run.sh PIPELINE=$PIPELINE VARIANT=$VARIANT EPISODES=$EPISODES HELDOUT=$HELDOUT STEPS=$STEPS_ZT/$STEPS_ZM/$STEPS_B1/$STEPS_B2 TRAIN_SET=${TRAIN_SET[*]:-} TRIALS=$TRIALS CLUSTERS=$CLUSTERS"

if [[ ${REUSE_DATA:-0} == 1 && -f $D/amc_norm_stats.json ]]; then
  log "reusing the dataset in $D (REUSE_DATA=1)"
else
phase generate "${LIMIT_GEN:-150}" $PY -m amc_jax.sim.generate --task all --episodes "$EPISODES" --split both \
  --ood-episodes "$(( (EPISODES + 3) / 4 ))" --heldout-episodes "$HELDOUT" --out "$D" --workers "$WORKERS" \
  --image-mode png --overwrite --quiet || exit 1
phase labels "${LIMIT_LABELS:-90}" $PY -m amc_jax.labels --dataset "$D" --robot builtin --no-progress || exit 1
phase norm "${LIMIT_NORM:-60}" $PY tools/compute_norm_stats.py --dataset "$D" || exit 1
fi

plan() {  # plan zt=N zm=N ... -> "STEPS BATCH" matched to those AMC stages
  local args=()
  for s in "$@"; do args+=(--stage "$s"); done
  $PY tools/matched_budget.py --variant "$VARIANT" --dataset "$D" "${args[@]}" "${SETS[@]}" --explain 2>>"$RES/run.log"
}
# each AMC stage's batch (its config with TRAIN_SET applied)
read -r _ BATCH_ZT < <(plan "zt=$STEPS_ZT") && read -r _ BATCH_ZM < <(plan "zm=$STEPS_ZM") \
  && read -r _ BATCH_B1 < <(plan "b1=$STEPS_B1") && read -r _ BATCH_B2 < <(plan "b2=$STEPS_B2") \
  || { log "cannot read the stage configs"; exit 1; }
UNIT=$(( STEPS_ZM * BATCH_ZM ))  # samples of one z_M stage: LIMIT_TRAIN is for this many
train() {  # train NAME CONFIG INIT ARGS: ARGS = the config argument without variant / dataset: steps=N,batch=B
  local name=$1 config=$2 init=() args=$4
  [[ -n $3 ]] && init=(--set "init_from=$W/$3")
  local steps batch
  steps=$(sed -n 's/.*steps=\([0-9]*\).*/\1/p' <<< "$args")
  batch=$(sed -n 's/.*batch=\([0-9]*\).*/\1/p' <<< "$args")
  local limit=$(( ${LIMIT_TRAIN:-110} * ( steps * batch + UNIT - 1 ) / UNIT ))
  phase "train_$name" "$limit" $PY -m amc_jax.train --config "configs/$config:$args,variant=$VARIANT,dataset=$D" \
    --workdir "$W/$name" "${init[@]}" --set progress=false --set data.num_workers="${DATA_WORKERS:-6}" \
    "${SETS[@]}" || return 1
  cp "$W/$name/loss_curves.png" "$RES/loss_$name.png" 2>/dev/null
  return 0
}
evaluate() {  # evaluate PROTOCOL NAME OUTDIR [--set ...]
  local protocol=$1 name=$2 out=$3; shift 3
  local limit=${LIMIT_EVAL:-120}
  [[ $protocol == closed_loop ]] && limit=${LIMIT_CL:-150}
  phase "eval_${out}" "$limit" $PY -m amc_jax.eval --protocol "$protocol" --checkpoint "$W/$name" --dataset "$D" \
    --out "$RES/$out" "$@"
}
steer=(--set steering.num_clusters="$CLUSTERS")
cl=(--set closed_loop.trials="$TRIALS")
[[ -n ${CL_MAX_STEPS:-} ]] && cl+=(--set closed_loop.max_steps="$CL_MAX_STEPS")  # smoke runs: shorter trials
all4=("${cl[@]}")
fruit=(--set "closed_loop.tasks=[fruit,fruit_ood]" "${cl[@]}")
contact=(--set "closed_loop.tasks=[plug,vase]" "${cl[@]}")

if [[ $PIPELINE == amc || $PIPELINE == all ]]; then
  train zt zt.py "" "steps=$STEPS_ZT,batch=$BATCH_ZT" || exit 1
  train zm zm.py zt "steps=$STEPS_ZM,batch=$BATCH_ZM" || exit 1
  evaluate steering zm steering "${steer[@]}"
  # the same interventions with the requested mode's code as the coordinate: execution without grounding (issue 16)
  evaluate steering zm steering_oracle "${steer[@]}" --set steering.coordinate=oracle
  evaluate latent zm latent --set latent_per_kind="${LATENT_PER_KIND:-900}" \
    --set mechanism_per_domain="${MECH_PER_DOMAIN:-32}"
  # AMC (force-free): the z_M checkpoint, the paper's force-free recipe, on all four tasks
  evaluate closed_loop zm closed_loop_amc "${all4[@]}" --set closed_loop_force=false
  train b1 b1.py zm "steps=$STEPS_B1,batch=$BATCH_B1" || exit 1
  train b2 b2.py b1 "steps=$STEPS_B2,batch=$BATCH_B2" || exit 1
  evaluate force b2 force --set force_examples="${FORCE_EXAMPLES:-50}"
  evaluate closed_loop b2 closed_loop_force "${contact[@]}"
  evaluate closed_loop b2 closed_loop_force_off "${contact[@]}" --set closed_loop_force=false  # ablation row
fi

if [[ $PIPELINE == baselines || $PIPELINE == all ]]; then
  want() { [[ " $BASELINES " == *" $1 "* ]]; }
  read -r S_ZM BT_ZM < <(plan "zt=$STEPS_ZT" "zm=$STEPS_ZM") || exit 1           # vs z_M
  read -r S_CONT BT_CONT < <(plan "b1=$STEPS_B1" "b2=$STEPS_B2") || exit 1           # continuation by B1 + B2
  read -r S_B2 BT_B2 < <(plan "zt=$STEPS_ZT" "zm=$STEPS_ZM" "b1=$STEPS_B1" "b2=$STEPS_B2") || exit 1  # vs B2
  log "matched budgets: z_T + z_M = $S_ZM x $BT_ZM, B1 + B2 = $S_CONT x $BT_CONT, z_T + z_M + B1 + B2 = $S_B2 x $BT_B2 (steps x batch)"
  if want pi05 && train pi05 baseline_pi05.py "" "steps=$S_ZM,batch=$BT_ZM"; then
    evaluate steering pi05 steering_pi05 "${steer[@]}"
    evaluate closed_loop pi05 closed_loop_pi05 "${all4[@]}"
    if train pi05_long baseline_pi05.py pi05 "steps=$S_CONT,batch=$BT_CONT"; then
      evaluate closed_loop pi05_long closed_loop_pi05_long "${contact[@]}"
    fi
  fi
  if want rss && train rss baseline_rss.py "" "steps=$S_ZM,batch=$BT_ZM"; then
    evaluate steering rss steering_rss "${steer[@]}"
    evaluate closed_loop rss closed_loop_rss "${fruit[@]}"
  fi
  # LA4VLA-style: la has z_T's recipe and budget, vla z_M's (the same stage configs, so matched stage by stage)
  if want la4vla && train la baseline_la4vla.py "" "stage=la,steps=$STEPS_ZT,batch=$BATCH_ZT" \
      && train la4vla baseline_la4vla.py la "stage=vla,steps=$STEPS_ZM,batch=$BATCH_ZM"; then
    evaluate steering la4vla steering_la4vla "${steer[@]}"
    evaluate closed_loop la4vla closed_loop_la4vla "${fruit[@]}"
  fi
  if want forcevla && train forcevla baseline_forcevla.py "" "steps=$S_B2,batch=$BT_B2"; then
    evaluate closed_loop forcevla closed_loop_forcevla "${contact[@]}"
  fi
fi

# the budget every trained checkpoint actually got (step x batch along init_from), beside the run log
$PY - "$W" "$RES/pipeline_budgets.json" <<'EOF' 2>>"$RES/run.log"
import json, sys
from pathlib import Path
from amc_jax.eval.budget import BudgetError, checkpoint_budget
w, out = Path(sys.argv[1]), Path(sys.argv[2])
got = {}
for d in sorted(p for p in w.iterdir() if (p / "checkpoints").is_dir()):
    try:
        b = checkpoint_budget(d)
        got[d.name] = {k: b[k] for k in ("updates", "samples", "complete")}
    except BudgetError as e:
        got[d.name] = {"error": str(e)}
prev = json.loads(out.read_text()) if out.is_file() else {}
out.write_text(json.dumps({**prev, **got}, indent=1) + "\n")
EOF
log "done"
if [[ -n ${TIER:-} ]]; then
  $PY experiments/sim_small/collect.py "$RES" --tier "$TIER" --machine "${MACHINE:-unspecified machine}" \
    --note "${NOTE:-}" | tee -a "$RES/run.log"
  $PY experiments/sim_small/collect.py --check --tier "$TIER" | tee -a "$RES/run.log"
fi
