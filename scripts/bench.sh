#!/usr/bin/env bash
# The benchmarks: speed against the Embree + NumPy peer and the Mitsuba 3 peer, start-up, rays
# per core, BVH build, first render, thread speed-up, memory, specialisation savings
# (bench/performance.py), and speed against accuracy (bench/accuracy.py). Results:
# bench/results/*.json, *.csv, *.png.
set -euo pipefail
cd "$(dirname "$0")/.."
# Mitsuba 3's llvm_ad_rgb variant aborts on Debian 12's libLLVM 15: Dr.Jit is pointed at
# libllvm19 (bench/peer_mitsuba.py sets DRJIT_LIBLLVM_PATH to it).
if ! dpkg -s libllvm19 >/dev/null 2>&1; then
    apt-get update && apt-get install -y libllvm19
fi
export DRJIT_LIBLLVM_PATH="${DRJIT_LIBLLVM_PATH:-/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1}"
python3 -m venv .venv
.venv/bin/python -m pip install -q -e '.[bench]'
.venv/bin/warpshade warmup -q
.venv/bin/python bench/performance.py "$@"
.venv/bin/python bench/accuracy.py --out bench/results
.venv/bin/python bench/report.py
