#!/usr/bin/env bash
# The benchmarks: speed against the Embree + NumPy peer and against the limit, thread speed-up,
# cold start, memory, specialisation savings (bench/performance.py), and speed against accuracy
# (bench/accuracy.py). Results: bench/results/*.json, *.csv, *.png.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q -e '.[bench]'
.venv/bin/warpshade warmup -q
.venv/bin/python bench/performance.py "$@"
.venv/bin/python bench/accuracy.py --out bench/results
