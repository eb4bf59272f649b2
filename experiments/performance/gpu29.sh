#!/usr/bin/env bash
# Issue 29's GPU measurements, in device calls of under 10 minutes each (paper variant, random bf16 weights, B = 1).
#   bash experiments/performance/gpu29.sh steps    # the step loop's variants (synthetic prefix: seconds to compile)
#   bash experiments/performance/gpu29.sh chunk    # the whole chunk and the RTC update beside the reference
#   bash experiments/performance/gpu29.sh steps_chunk   # both in one call (DEADLINE seconds, default 570)
#   bash experiments/performance/gpu29.sh train    # train step per remat policy, plain and fused AdamW
#   bash experiments/performance/gpu29.sh train_search   # the largest batch that fits (DEADLINE seconds)
# Every run's log and JSON go to $OUT/<phase>/ and are packed into $OUT/<phase>.tgz after each run, so a call cut
# short still returns what finished; each run's kernel trace summary (tools/trace_summary.py) is in its log / JSON. A persistent compile cache in /tmp/jcache serves later calls on a warm machine.
# Extra arguments after the phase are passed to every bench_backbone run of it (e.g. --unroll-steps).
set -u
phase=${1:?steps | chunk | steps_chunk | train | train_search}
shift
out=${OUT:-/tmp/out}/$phase
mkdir -p "$out"
export JAX_PLATFORMS=${JAX_PLATFORMS:-cuda} XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt"
B=("${PYTHON:-python}" tools/bench_backbone.py --variant "${VARIANT:-paper}" --batch 1 --amc-xattn --compile-cache /tmp/jcache)
CB_ALL="FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"

run() {  # run NAME SECONDS ARGS...: one benchmark process under a deadline, then repack the results
    local name=$1 secs=$2
    shift 2
    echo "=== $name ($(date -u +%H:%M:%S), limit ${secs}s)" | tee -a "$out/index.txt"
    timeout "$secs" "${B[@]}" "$@" --profile "/tmp/trace/$phase/$name" --profile-calls 5 --out "$out/$name.json" \
        >"$out/$name.log" 2>&1
    echo "rc=$? $name" | tee -a "$out/index.txt"
    tail -n 40 "$out/$name.log" | grep -v "^WARNING\|^I0000\|^W0000" | tail -n 25
    tar czf "$out.tgz" -C "$out" .
}

t0=$(date +%s)
left() { echo $((${DEADLINE:-570} - ($(date +%s) - t0))); }  # seconds left of this call's budget

steps() {
    R=(--mode rtc --synthetic-prefix --no-reference --runs 30 --warmup 3)
    run default 150 "${R[@]}" "$@"  # the first run pays the machine's cold start (CUDA init, autotuning)
    run stacked 90 "${R[@]}" --no-unstack "$@"  # call 2's best (fold + fuse, stacked layer slices)
    run before_this_issue 90 "${R[@]}" --no-fuse --no-hoist-xattn --no-unstack "$@"
    [[ ${ALL_VARIANTS:-0} == 1 ]] && run split_kv 90 "${R[@]}" --split-kv "$@"
    [[ ${ALL_VARIANTS:-0} == 1 ]] && run no_fuse 90 "${R[@]}" --no-fuse "$@"
}

case $phase in
steps)  # the variants measured in the first call (2026-12-25, H100): kept for the record, not rerun by default
    steps "$@"
    if [[ ${ALL_VARIANTS:-0} == 1 ]]; then
        R=(--mode rtc --synthetic-prefix --no-reference --runs 30 --warmup 3)
        run cmdbuf_while 90 "${R[@]}" "--xla-flags=--xla_gpu_enable_command_buffer=$CB_ALL" "$@"
        run cudnn_attention 90 "${R[@]}" --step-attention cudnn "$@"
        run unroll_steps 200 "${R[@]}" --unroll-steps "$@"
    fi
    ;;
chunk)
    run fast 420 --mode fast --runs 30 --warmup 3 "$@"
    ;;
steps_chunk)  # both in one call: the chunk gets what the steps left of the deadline
    steps "$@"
    run fast "$(left)" --mode fast --runs 30 --warmup 3 "$@"
    ;;
train)  # the last call's H200 row: nothing_saveable at 32 gave 40.3% MFU, dots_saveable at 32 ran out of memory
    T=(--mode train --train-runs 5 --optimizer plain,fused)
    run train_nothing32 200 "${T[@]}" --train-batches 32 --remat nothing_saveable "$@"
    run train_saveattn32 200 "${T[@]}" --train-batches 32 --remat save_attention,offload_attention "$@"
    run train_dots16 200 "${T[@]}" --train-batches 16 --remat dots_saveable,offload_dots "$@"
    ;;
train_search)  # the largest batch that fits per policy (doubling from 16 until out of memory, then bisection)
    S=(--mode train --train-runs 3 --train-batches auto --start-batch 16 --batch-step 4)
    run search_saveattn "$(left)" "${S[@]}" --remat save_attention,offload_attention "$@"
    ;;
*)
    echo "unknown phase $phase" >&2
    exit 2
    ;;
esac
tar czf "$out.tgz" -C "$out" .  # the traces stay in /tmp/trace (too large to return); their summaries are in the logs
ls -la "$out"
