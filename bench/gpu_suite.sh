#!/usr/bin/env bash
# The GPU benchmark run (device machine): python -m bench per module with a time box each,
# plus the 10,000-point gain search of the full vanilla protocol. Results -> $1 (JSON).
set -u
out=${1:-bench/results}
mkdir -p "$out"
nvidia-smi -L
export PYTHONUNBUFFERED=1
run() { local t=$1; shift; timeout "$t" python -m bench --out "$out" --only "$@" 2>&1 | grep -v "^  " | tail -4; }
run 100 plant
run 170 closed_loop
run 60 step_latency
run 50 mpc
timeout 150 python - "$out" <<'PY' 2>&1 | tail -3
import json, sys, maic_jax
from maic_jax import precision
precision.configure()
import jax
import bench.sweeps as s
r = s.gain_search_time(10_000, chunk=10_000)
r.update(device_kind=jax.devices()[0].device_kind, platform=jax.default_backend())
open(f"{sys.argv[1]}/gain_search_10k-gpu.json", "w").write(json.dumps(r, indent=2, default=float))
print(r)
PY
