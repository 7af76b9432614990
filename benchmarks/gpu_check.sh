#!/usr/bin/env bash
# The GPU check: EGL on the NVIDIA driver, and `genflow bop-csv` on five lmo-dev images with
# --device cuda against --device cpu, per stage (benchmarks/profile_pipeline.py), in one short run.
#
#   benchmarks/gpu_check.sh prepare     here, once: .whl and .gl (scripts/gpu_env.sh) and a copy of
#                                       ../shared/data/lmo-dev in .lmo-dev (../shared does not travel)
#   benchmarks/gpu_check.sh run [N]     there: the device tool's
#       run(command="bash benchmarks/gpu_check.sh run", carry=[".whl", ".gl", ".lmo-dev"], timeout_s=540)
#     (here it runs too, on the CPU: `--device cuda` is then refused in one line and the CPU table printed)
# Put the two tables, with the device line, in docs/benchmarks.md.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/gpu_env.sh
IMAGES=${2:-5}

case "${1:-}" in
    prepare)
        gpu_prepare
        gpu_exclude .lmo-dev
        rm -rf .lmo-dev && cp -r ../shared/data/lmo-dev .lmo-dev
        du -sh .whl .gl .lmo-dev ;;
    run)
        gpu_setup
        command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
        cd benchmarks
        for device in cuda cpu; do
            echo "== --device $device"
            $PY profile_pipeline.py --dataset ../.lmo-dev --images "$IMAGES" --out "../out/gpu_check_$device" -- --device "$device" \
                || echo "(--device $device did not run)"
        done ;;
    *) echo "usage: benchmarks/gpu_check.sh prepare | run [IMAGES]" >&2; exit 2 ;;
esac
