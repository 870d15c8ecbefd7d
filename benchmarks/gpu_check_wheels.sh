#!/usr/bin/env bash
# Download into .whl/ (repository root, git-ignored) the wheels that benchmarks/gpu_check.sh
# installs on a GPU machine without internet whose Python has torch, numpy, opencv, pillow,
# huggingface-hub, safetensors, PyYAML and tqdm but not the rest of diffpour's imports:
#
#   benchmarks/gpu_check_wheels.sh            # CPython 3.12, manylinux x86-64
#   PY_VERSION=3.11 benchmarks/gpu_check_wheels.sh
#
# Versions are those of constraints.txt. antlr4-python3-runtime has no wheel on the index,
# so one is built from its source release (pure Python). Needs pip and internet access.
set -eu -o pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$REPO"
PYTHON=${PYTHON:-python3}
PY_VERSION=${PY_VERSION:-3.12}
PACKAGES=(diffusers hydra-core omegaconf zarr numcodecs donfig google-crc32c imagecodecs)

pin() {  # the constraints.txt line of a package, or its bare name
    grep -i -m1 -E "^$1==" constraints.txt || echo "$1"
}

mkdir -p .whl
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 \
         manylinux2014_x86_64 manylinux1_x86_64; do
    platforms+=(--platform "$p")
done
specs=()
for name in "${PACKAGES[@]}"; do
    specs+=("$(pin "$name")")
done
"$PYTHON" -m pip download -q --no-deps --only-binary=:all: --python-version "$PY_VERSION" \
    --implementation cp "${platforms[@]}" -d .whl "${specs[@]}"
"$PYTHON" -m pip wheel -q --no-deps -w .whl "$(pin antlr4-python3-runtime)"
ls -l .whl
du -sh .whl
