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
# training run, both sides) WORKERS DATA_WORKERS TRIALS CL_WORKERS CLUSTERS LATENT_PER_KIND MECH_PER_DOMAIN FORCE_EXAMPLES
# CL_MAX_STEPS (closed-loop trial length cap, for smoke runs); ACTION_MODE=absolute (norm stats and every training run
# on absolute joint targets: the encoding that replays in closed loop, experiments/closed_loop; default: delta);
# BASELINES="pi05 rss la4vla forcevla"; time limits in seconds: BUDGET (this call), LIMIT_GEN, LIMIT_LABELS,
# LIMIT_TRAIN (per STEPS x z_M-batch of samples; longer baseline runs get proportionally more), LIMIT_EVAL, LIMIT_CL;
# REUSE_DATA=1 keeps $WORKDIR/data. Results land in $RESULTS (default $WORKDIR/results), packed into
# $OUT/results.tgz after every phase and on exit; TIER (+ MACHINE, NOTE) files them with collect.py at the end.
#
# Resumable, as a chain of calls (issue 28): the same command, called again, continues where the last call stopped.
# - A phase that succeeded writes a done-marker ($WORKDIR/.done/NAME, holding its command line); a later call with
#   the same command line skips it. A phase that failed is marked NAME.failed and skipped too (RETRY=1 reruns it).
#   Regenerating the dataset (the generate phase runs) deletes every marker, training workdir and result first:
#   nothing trained or evaluated on an earlier dataset is resumed or packed.
# - BUDGET is this call's wall clock (e.g. 540 for a 10-minute device call). A training phase (resumable: it
#   continues from its newest checkpoint) starts while MIN_TRAIN seconds are left and gets the rest as its limit; any
#   other phase starts only if its whole limit fits. MARGIN seconds are kept for the save and the packing. The first
#   phase that does not fit stops the call: no later phase starts, and the script exits 75 (rerun to continue).
# - Each phase runs in its own session (setsid) under `timeout --foreground`: at its limit only the phase's main
#   process gets SIGTERM (training saves the current step and exits 75), never its compile subprocesses (ptxas);
#   GRACE seconds later it is killed. SIGTERM / SIGINT to this script are forwarded the same way to the running
#   phase; the script waits for it, packs the results and exits 143.
# Exit status: 0 everything done, 75 stopped by the budget or a phase's limit (rerun to continue), 1 a stage failed,
# 143 terminated.
set -uo pipefail
VARIANT=${VARIANT:-small}
PIPELINE=${PIPELINE:-amc}
BASELINES=${BASELINES:-pi05 rss la4vla forcevla}
read -ra TRAIN_SET <<< "${TRAIN_SET:-}"
SETS=("${TRAIN_SET[@]/#/--set=}")
NORM_MODE=()
if [[ -n ${ACTION_MODE:-} && $ACTION_MODE != delta ]]; then
  NORM_MODE=(--action-mode "$ACTION_MODE")
  SETS+=("--set=data.action_mode=$ACTION_MODE")
fi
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
DONE=$W/.done
PY=${PYTHON:-python3}
mkdir -p "$OUT" "$W" "$DONE"
RES=${RESULTS:-$W/results}
mkdir -p "$RES"
BUDGET=${BUDGET:-100000}
MARGIN=${MARGIN:-30}
MIN_TRAIN=${MIN_TRAIN:-60}
GRACE=${GRACE:-120}
STOP=0      # 1: no further phase starts in this call (budget, a phase's limit, a signal)
TERMED=0    # 1: this script got SIGTERM / SIGINT
CHILD=""    # pid of the running phase (its session leader: timeout)
export PYTHONUNBUFFERED=1
# the persistent compilation cache (amc_jax._env) beside the checkpoints: warm calls reuse every compiled program
export AMC_JAX_CACHE=${AMC_JAX_CACHE:-$W/xla_cache}
pack() { tar czf "$OUT/results.tgz" -C "$RES" . 2>/dev/null; cp "$RES/run.log" "$OUT/run.log" 2>/dev/null; }
log() { echo "[run.sh $(date +%H:%M:%S)] $*" | tee -a "$RES/run.log"; }
on_signal() {  # forward to the running phase only (not its process group: its compilers finish), then stop
  TERMED=1 STOP=1
  log "$1 received: stopping${CHILD:+ (forwarding SIGTERM to pid $CHILD, waiting for it)}"
  [[ -n $CHILD ]] && kill -TERM "$CHILD" 2>/dev/null
}
trap 'on_signal SIGTERM' TERM
trap 'on_signal SIGINT' INT
trap pack EXIT
phase() {  # phase NAME LIMIT cmd... (TRAIN=1 in the environment of the call: resumable, may start with less time)
  local name=$1 limit=$2; shift 2
  local sig marker=$DONE/$name
  sig=$(printf '%q ' "$@")
  if [[ -f $marker && $(cat "$marker") == "$sig" ]]; then log "skip $name: done in an earlier call"; return 0; fi
  if [[ -f $marker.failed && $(cat "$marker.failed") == "$sig" && ${RETRY:-0} != 1 ]]; then
    log "skip $name: failed in an earlier call (RETRY=1 reruns it; log: $RES/$name.log)"; return 1
  fi
  (( STOP )) && return 75
  local t0=$SECONDS left=$((BUDGET - SECONDS - MARGIN)) need=$limit
  (( ${TRAIN:-0} )) && need=$MIN_TRAIN
  if (( left < need )); then
    log "stop before $name: ${left}s left of this call's budget, it needs ${need}s; rerun to continue"
    STOP=1; return 75
  fi
  (( left < limit )) && limit=$left
  if (( ${FRESH:-0} )); then  # a new dataset: nothing trained or evaluated on the old one may be resumed or skipped
    log "$name runs: deleting the done-markers, training workdirs and results of earlier calls"
    rm -rf "$DONE" "$W/.plan" && mkdir -p "$DONE"
    for d in "$W"/*/; do [[ -d $d/checkpoints ]] && rm -rf "$d"; done
    find "$RES" -mindepth 1 ! -name run.log -exec rm -rf {} +
  fi
  log "start $name (limit ${limit}s)"
  rm -f "$marker" "$marker.failed"
  echo "=== $(date -u +%FT%TZ) start (limit ${limit}s)" >> "$RES/$name.log"  # a resumed phase appends to its log
  # own session: a signal to this script's process group does not reach the phase's compilers
  setsid timeout --foreground --preserve-status -k "$GRACE" "$limit" "$@" >> "$RES/$name.log" 2>&1 < /dev/null &
  CHILD=$!
  wait "$CHILD"
  local rc=$?
  while kill -0 "$CHILD" 2>/dev/null; do wait "$CHILD"; rc=$?; done  # a trapped signal interrupts wait
  CHILD=""
  log "end $name rc=$rc in $((SECONDS - t0))s"
  tail -n 3 "$RES/$name.log" | sed 's/^/    /' | tee -a "$RES/run.log"
  if (( rc == 0 )); then
    echo "$sig" > "$marker"
  elif (( TERMED || rc == 75 || rc == 124 || rc == 137 || rc == 143 )); then
    log "$name stopped before it finished (rc=$rc): a rerun resumes it"; STOP=1; rc=75
  else
    echo "$sig" > "$marker.failed"
  fi
  pack
  return $rc
}
finish() {  # exit status of a call that stopped early (75: rerun to continue) or failed
  local rc=${1:-1}
  (( TERMED )) && rc=143
  (( STOP && rc != 143 )) && rc=75
  log "call ends (rc=$rc)"; pack; exit "$rc"
}
log "run.sh PIPELINE=$PIPELINE VARIANT=$VARIANT EPISODES=$EPISODES HELDOUT=$HELDOUT STEPS=$STEPS_ZT/$STEPS_ZM/$STEPS_B1/$STEPS_B2 TRAIN_SET=${TRAIN_SET[*]:-} TRIALS=$TRIALS CLUSTERS=$CLUSTERS"

if [[ ${REUSE_DATA:-0} == 1 && -f $D/amc_norm_stats.json ]]; then
  log "reusing the dataset in $D (REUSE_DATA=1)"
else
FRESH=1 phase generate "${LIMIT_GEN:-150}" $PY -m amc_jax.sim.generate --task all --episodes "$EPISODES" \
  --split both --ood-episodes "$(( (EPISODES + 3) / 4 ))" --heldout-episodes "$HELDOUT" --out "$D" \
  --workers "$WORKERS" --image-mode png --overwrite --quiet || finish $?
phase labels "${LIMIT_LABELS:-90}" $PY -m amc_jax.labels --dataset "$D" --robot builtin --no-progress || finish $?
phase norm "${LIMIT_NORM:-60}" $PY tools/compute_norm_stats.py --dataset "$D" "${NORM_MODE[@]}" || finish $?
fi

plan() {  # plan zt=N zm=N ... -> "STEPS BATCH" matched to those AMC stages (kept in $W/.plan for later calls)
  local args=() key
  for s in "$@"; do args+=(--stage "$s"); done
  key=$W/.plan/$(printf '%q ' "$VARIANT" "${args[@]}" "${SETS[@]}" | md5sum | cut -c1-16)
  if [[ ! -s $key ]]; then
    mkdir -p "$W/.plan"
    $PY tools/matched_budget.py --variant "$VARIANT" --dataset "$D" "${args[@]}" "${SETS[@]}" --explain \
      2>>"$RES/run.log" > "$key.tmp" && mv "$key.tmp" "$key" || { rm -f "$key.tmp"; return 1; }
  fi
  cat "$key"
}
# each AMC stage's batch (its config with TRAIN_SET applied)
read -r _ BATCH_ZT < <(plan "zt=$STEPS_ZT") && read -r _ BATCH_ZM < <(plan "zm=$STEPS_ZM") \
  && read -r _ BATCH_B1 < <(plan "b1=$STEPS_B1") && read -r _ BATCH_B2 < <(plan "b2=$STEPS_B2") \
  || { log "cannot read the stage configs"; finish 1; }
UNIT=$(( STEPS_ZM * BATCH_ZM ))  # samples of one z_M stage: LIMIT_TRAIN is for this many
train() {  # train NAME CONFIG INIT ARGS: ARGS = the config argument without variant / dataset: steps=N,batch=B
  local name=$1 config=$2 init=() args=$4
  [[ -n $3 ]] && init=(--set "init_from=$W/$3")
  local steps batch
  steps=$(sed -n 's/.*steps=\([0-9]*\).*/\1/p' <<< "$args")
  batch=$(sed -n 's/.*batch=\([0-9]*\).*/\1/p' <<< "$args")
  local limit=$(( ${LIMIT_TRAIN:-110} * ( steps * batch + UNIT - 1 ) / UNIT ))
  TRAIN=1 phase "train_$name" "$limit" $PY -m amc_jax.train \
    --config "configs/$config:$args,variant=$VARIANT,dataset=$D" --workdir "$W/$name" "${init[@]}" \
    --set progress=false --set data.num_workers="${DATA_WORKERS:-6}" "${SETS[@]}" || return $?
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
# closed-loop trials run in CL_WORKERS processes (each builds its own policy; a trial's record does not depend on it)
cl=(--set closed_loop.trials="$TRIALS" --set closed_loop.workers="${CL_WORKERS:-1}")
[[ -n ${CL_MAX_STEPS:-} ]] && cl+=(--set closed_loop.max_steps="$CL_MAX_STEPS")  # smoke runs: shorter trials
all4=("${cl[@]}")
fruit=(--set "closed_loop.tasks=[fruit,fruit_ood]" "${cl[@]}")
contact=(--set "closed_loop.tasks=[plug,vase]" "${cl[@]}")

if [[ $PIPELINE == amc || $PIPELINE == all ]]; then
  train zt zt.py "" "steps=$STEPS_ZT,batch=$BATCH_ZT" || finish $?
  train zm zm.py zt "steps=$STEPS_ZM,batch=$BATCH_ZM" || finish $?
  evaluate steering zm steering "${steer[@]}"
  # the same interventions with the requested mode's code as the coordinate: execution without grounding (issue 16)
  evaluate steering zm steering_oracle "${steer[@]}" --set steering.coordinate=oracle
  evaluate latent zm latent --set latent_per_kind="${LATENT_PER_KIND:-900}" \
    --set mechanism_per_domain="${MECH_PER_DOMAIN:-32}"
  # AMC (force-free): the z_M checkpoint, the paper's force-free recipe, on all four tasks
  evaluate closed_loop zm closed_loop_amc "${all4[@]}" --set closed_loop_force=false
  # replay of the recorded fruit training layouts (issue 26): a policy that fits its demonstrations must redo them
  evaluate closed_loop zm closed_loop_replay --set "closed_loop.tasks=[fruit]" --set closed_loop.layouts=replay \
    --set closed_loop.trials="$EPISODES" --set closed_loop.workers="${CL_WORKERS:-1}" --set closed_loop_force=false
  (( STOP )) && finish 75  # B1 starts only after z_M's evaluations are done or skipped for good
  train b1 b1.py zm "steps=$STEPS_B1,batch=$BATCH_B1" || finish $?
  train b2 b2.py b1 "steps=$STEPS_B2,batch=$BATCH_B2" || finish $?
  evaluate force b2 force --set force_examples="${FORCE_EXAMPLES:-50}"
  evaluate closed_loop b2 closed_loop_force "${contact[@]}"
  evaluate closed_loop b2 closed_loop_force_off "${contact[@]}" --set closed_loop_force=false  # ablation row
fi

if [[ $PIPELINE == baselines || $PIPELINE == all ]]; then
  want() { [[ " $BASELINES " == *" $1 "* ]]; }
  read -r S_ZM BT_ZM < <(plan "zt=$STEPS_ZT" "zm=$STEPS_ZM") || finish 1           # vs z_M
  read -r S_CONT BT_CONT < <(plan "b1=$STEPS_B1" "b2=$STEPS_B2") || finish 1           # continuation by B1 + B2
  read -r S_B2 BT_B2 < <(plan "zt=$STEPS_ZT" "zm=$STEPS_ZM" "b1=$STEPS_B1" "b2=$STEPS_B2") || finish 1  # vs B2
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

(( TERMED )) && finish 143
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
(( STOP )) && finish 75
log "done: every phase of PIPELINE=$PIPELINE has finished"
if [[ -n ${TIER:-} ]]; then
  $PY experiments/sim_small/collect.py "$RES" --tier "$TIER" --machine "${MACHINE:-unspecified machine}" \
    --note "${NOTE:-}" | tee -a "$RES/run.log"
  $PY experiments/sim_small/collect.py --check --tier "$TIER" | tee -a "$RES/run.log"
fi
