#!/usr/bin/env bash
# GPU check of the thesis configuration in under 10 minutes on one GPU:
#   inference (bench_inference.py: DDPM-100 / DDIM-10 chunk at batch 1, eager with bf16 and the
#   frame cache, then the UNet compiled with CUDA graphs) and thesis-config training at
#   batch 64 (bench_train_step.py on synthetic data: 75 s of timed steps in fp32, then 75 s
#   under bf16 autocast; median s/step after warm-up, torch.cuda.max_memory_allocated).
#
#   benchmarks/gpu_check.sh [OUT_DIR]     # default: $OUT, else reports/gpu_check/<UTC date>
#
# Writes OUT_DIR/<step>.json and <step>.log for each step, steps.tsv (exit code and seconds
# per step) and summary.json (device, torch / CUDA versions, each figure beside its H100
# target), and prints the summary. A step that fails or runs out of time is recorded with the
# end of its log, and the next one runs. Each step has its own `timeout`; together they stay
# within 10 minutes.
#
# Environment:
#   PYTHON=python3   the interpreter (needs torch; the rest can come as wheels, below)
#   DEVICE=cuda      cpu runs the same steps on the CPU (with SMOKE=1 for a quick check)
#   SMOKE=1          one DDIM-10 chunk (fp32, no compile) and the tiny training preset, a
#                    few steps each: about a minute on a CPU
#   WHEELS=.whl      wheels in this folder (default: .whl in the repository root) are
#                    installed first into $SITE (default /tmp/site), for a machine without
#                    the packages and without internet; benchmarks/gpu_check_wheels.sh
#                    downloads them
#   GPU_CHECK_COMMIT the commit to record (default: git rev-parse HEAD, where there is a .git)
# The repository root goes on PYTHONPATH, so diffpour imports without being installed.
set -u -o pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$REPO" || exit 1
PYTHON=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
SMOKE=${SMOKE:-0}
SITE=${SITE:-/tmp/site}
WHEELS=${WHEELS:-.whl}
DEST=${1:-${OUT:-reports/gpu_check/$(date -u +%Y-%m-%d)}}
mkdir -p "$DEST" || exit 1
DEST=$(cd "$DEST" && pwd)
export DEVICE SMOKE
export PYTHONUNBUFFERED=1 WANDB_MODE=disabled HYDRA_FULL_ERROR=1
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
GPU_CHECK_COMMIT=${GPU_CHECK_COMMIT:-$(git -C "$REPO" rev-parse HEAD 2>/dev/null || true)}
export GPU_CHECK_COMMIT

printf 'step\trc\tseconds\ttimeout_s\tnote\n' >"$DEST/steps.tsv"

# run_step NAME TIMEOUT_S COMMAND...: COMMAND's output goes to NAME.log (and the terminal);
# its exit code and duration go to steps.tsv.
run_step() {
    local name=$1 limit=$2 start rc ms
    shift 2
    echo "== $name (limit ${limit} s): $*"
    start=$(date +%s%N)
    timeout -k 5 "$limit" "$@" 2>&1 | tee "$DEST/$name.log"
    rc=${PIPESTATUS[0]}
    ms=$((($(date +%s%N) - start) / 1000000))
    printf '%s\t%s\t%d.%03d\t%s\t\n' "$name" "$rc" $((ms / 1000)) $((ms % 1000)) "$limit" \
        >>"$DEST/steps.tsv"
    [ "$rc" -eq 0 ] || echo "== $name failed (exit code $rc), going on"
}

skip_step() {  # skip_step NAME REASON
    echo "== $1 skipped: $2"
    printf '%s\tskipped\t0\t0\t%s\n' "$1" "$2" >>"$DEST/steps.tsv"
}

shopt -s nullglob
wheels=("$WHEELS"/*.whl)
shopt -u nullglob
if [ ${#wheels[@]} -gt 0 ]; then
    run_step wheels 25 "$PYTHON" -m pip install -q --no-index --no-deps --no-compile \
        --no-cache-dir --upgrade --target "$SITE" "${wheels[@]}"
    export PYTHONPATH="$SITE:$PYTHONPATH"
fi

# Time limits in seconds: wheels 25 + env 25 + inference 90 + compiled 170 + 2 x train 130
# = 570, plus 5 s of grace per step: within 10 minutes. A training step times steps for at
# most 75 s after ~20 s of setup (imports, synthetic data, building the model).
if [ "$SMOKE" != 0 ]; then
    inference=(--variants multi_view_torque --schedulers ddim10 --repeats 1 --warmup 0
               --unet-repeats 1)
    compiled=(--variants multi_view_torque --schedulers ddim10 --repeats 2 --warmup 3
              --unet-repeats 2)
    train=(--presets tiny --batch-size 4 --warmup 1 --steps 2)
    t_env=60 t_inference=90 t_compiled=120 t_train=60
else
    inference=(--variants multi_view_torque --repeats 30 --warmup 3 --unet-repeats 100
               --bf16 --frame-cache)
    compiled=(--variants multi_view_torque --repeats 30 --warmup 5 --unet-repeats 100)
    train=(--presets thesis --batch-size 64 --warmup 3 --steps 2000 --max-seconds 75)
    t_env=25 t_inference=90 t_compiled=170 t_train=130
fi

run_step env "$t_env" "$PYTHON" benchmarks/gpu_check.py env "$DEST"
run_step inference "$t_inference" "$PYTHON" benchmarks/bench_inference.py --device "$DEVICE" \
    "${inference[@]}" --json "$DEST/inference.json"
if [ "$SMOKE" != 0 ] && [ "$DEVICE" = cpu ]; then
    skip_step inference_compiled "SMOKE on a CPU: compiling takes minutes there"
else
    run_step inference_compiled "$t_compiled" "$PYTHON" benchmarks/bench_inference.py \
        --device "$DEVICE" --compile "${compiled[@]}" --json "$DEST/inference_compiled.json"
fi
for precision in no bf16; do
    name=train_fp32
    [ "$precision" = bf16 ] && name=train_bf16
    run_step "$name" "$t_train" "$PYTHON" benchmarks/bench_train_step.py --device "$DEVICE" \
        "${train[@]}" --mixed-precision "$precision" --channels-last off --no-baseline \
        --json "$DEST/$name.json"
done

timeout -k 5 30 "$PYTHON" benchmarks/gpu_check.py summary "$DEST"
