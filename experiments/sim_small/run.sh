#!/usr/bin/env bash
# One-command simulation reproduction: generate the built-in dataset, label it, train
# z_T -> z_M -> B1 -> B2 and run the evaluation protocols, writing tables/PNGs under $OUT.
#
#   VARIANT=small EPISODES=16 STEPS=400 WORKERS=14 OUT=/tmp/out bash experiments/sim_small/run.sh   # H100, < 10 min
#   VARIANT=tiny EPISODES=2 STEPS=4 WORKERS=2 OUT=/tmp/out bash experiments/sim_small/run.sh        # CPU smoke run
#   PIPELINE=baselines ... bash experiments/sim_small/run.sh   # the four baselines instead of AMC (same data, budget)
#
# REUSE_DATA=1 keeps a dataset already generated, labeled and normalized in $WORKDIR/data.
# PIPELINE: amc (z_T -> z_M -> B1 -> B2 and all four protocols) | baselines (fine-tuned pi0.5, RSS, LA4VLA-style,
# ForceVLA: steering for the first three, closed loop for all, as in the paper's tables) | all (both, in that order).
#
# Each phase has its own time limit (LIMIT_* seconds) so a slow phase cannot eat the whole budget of a
# 10-minute GPU command; whatever finished is packed into $OUT/results.tgz.
set -uo pipefail
VARIANT=${VARIANT:-small}
PIPELINE=${PIPELINE:-amc}
BASELINES=${BASELINES:-pi05 rss la4vla forcevla}  # which baselines PIPELINE=baselines runs
read -ra TRAIN_SET <<< "${TRAIN_SET:-}"  # extra overrides for every training run, e.g. "peak_lr=3e-3 min_lr=3e-4"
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

if [[ ${REUSE_DATA:-0} == 1 && -f $D/amc_norm_stats.json ]]; then
  log "reusing the dataset in $D (REUSE_DATA=1)"
else
phase generate "${LIMIT_GEN:-150}" $PY -m amc_jax.sim.generate --task all --episodes "$EPISODES" --split both \
  --ood-episodes "$(( (EPISODES + 3) / 4 ))" --out "$D" --workers "$WORKERS" --image-mode png --overwrite --quiet || exit 1
phase labels "${LIMIT_LABELS:-90}" $PY -m amc_jax.labels --dataset "$D" --robot builtin --no-progress || exit 1
phase norm "${LIMIT_NORM:-60}" $PY tools/compute_norm_stats.py --dataset "$D" || exit 1
fi

train() {  # train NAME CONFIG [init_from] [extra config args, e.g. "stage=la,"]
  local name=$1 config=$2 init=()
  [[ -n ${3:-} ]] && init=(--set "init_from=$W/$3")
  phase "train_$name" "${LIMIT_TRAIN:-110}" $PY -m amc_jax.train \
    --config "configs/$config:${4:-}variant=$VARIANT,dataset=$D,steps=$STEPS" \
    --workdir "$W/$name" "${init[@]}" --set progress=false --set data.num_workers="${DATA_WORKERS:-6}" \
    "${TRAIN_SET[@]/#/--set=}" || return 1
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

if [[ $PIPELINE == amc || $PIPELINE == all ]]; then
prev=""
for stage in zt zm b1 b2; do
  train "$stage" "$stage.py" "$prev" || exit 1
  if [[ $stage == zm ]]; then
    evaluate steering zm steering --set steering.num_clusters="$CLUSTERS"
    evaluate latent zm latent --set latent_samples=400
  fi
  prev=$stage
done
evaluate force b2 force --set force_examples=40
# Closed loop: "AMC" without the force route on all four tasks, "AMC + Force" on the contact tasks (paper Tab. main).
evaluate closed_loop b2 closed_loop --set closed_loop.trials="$TRIALS" --set "closed_loop.tasks=[plug,vase]"
evaluate closed_loop b2 closed_loop_noforce --set closed_loop.trials="$TRIALS" --set closed_loop_force=false
fi

if [[ $PIPELINE == baselines || $PIPELINE == all ]]; then
  # Steering table rows: fine-tuned pi0.5, LA4VLA-style, RSS; closed-loop table: fruit columns for those three,
  # contact columns for pi0.5 and ForceVLA (the paper's "--" cells are not run).
  fruit=(--set "closed_loop.tasks=[fruit,fruit_ood]" --set closed_loop.trials="$TRIALS")
  contact=(--set "closed_loop.tasks=[plug,vase]" --set closed_loop.trials="$TRIALS")
  want() { [[ " $BASELINES " == *" $1 "* ]]; }
  if want pi05 && train pi05 baseline_pi05.py; then
    evaluate steering pi05 steering_pi05 --set steering.num_clusters="$CLUSTERS"
    evaluate closed_loop pi05 closed_loop_pi05 --set closed_loop.trials="$TRIALS"
  fi
  if want rss && train rss baseline_rss.py; then
    evaluate steering rss steering_rss --set steering.num_clusters="$CLUSTERS"
    evaluate closed_loop rss closed_loop_rss "${fruit[@]}"
  fi
  if want la4vla && train la baseline_la4vla.py "" stage=la, && train la4vla baseline_la4vla.py la stage=vla,; then
    evaluate steering la4vla steering_la4vla --set steering.num_clusters="$CLUSTERS"
    evaluate closed_loop la4vla closed_loop_la4vla "${fruit[@]}"
  fi
  if want forcevla && train forcevla baseline_forcevla.py; then
    evaluate closed_loop forcevla closed_loop_forcevla "${contact[@]}"
  fi
fi
log "done"
