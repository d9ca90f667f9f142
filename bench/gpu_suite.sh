#!/usr/bin/env bash
# The GPU benchmark run on the device machine, in time-boxed parts:
#   bash bench/gpu_suite.sh OUT bench        the python -m bench modules (JSON each), then search
#   bash bench/gpu_suite.sh OUT core         latencies, MPC, trials/s, AIC closed loop (~4 min)
#   bash bench/gpu_suite.sh OUT search       the 10,000-point gain search of the full vanilla protocol
#   bash bench/gpu_suite.sh OUT mvae         50k image set with the in-loop camera, full MVAE, bench/vae
# JSON lands in /tmp/r and is packed into OUT/results.tgz (the device returns few files), the
# log in OUT/<part>.log. Unpack into bench/results/ and run `python -m bench --render-only`.
set -u
out=${1:?OUT dir}
part=${2:-bench}
r=/tmp/r
mkdir -p "$r" "$out"
export PYTHONUNBUFFERED=1 MUJOCO_GL=disable
exec > >(tee -a "$out/$part.log") 2>&1
nvidia-smi -L
python3 -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)"
run() { local t=$1; shift; echo "== $* ($(date +%T))"; timeout "$t" python3 -m bench --out "$r" --only "$@" 2>&1 | grep -v "^  "; }
case $part in
core)  # the smallest useful GPU call: latencies, MPC, trials/s, AIC closed loop
  run 50 step_latency
  run 35 mpc
  run 40 sweeps
  timeout 60 python3 -c "import json, maic_jax, jax; from maic_jax import precision; precision.configure(); import bench.closed_loop as c; r = c.run(controllers=('aic',), batches=[1, 131072]); r.update(platform='gpu', device_kind=jax.devices()[0].device_kind, command='bench.closed_loop.run(controllers=(aic,), batches=[1, 131072])'); open('$r/closed_loop-gpu.json', 'w').write(json.dumps(r, indent=2, default=float)); print(r)"
  BENCH_VAE_PARTIAL=$r/vae-partial.json timeout 35 python3 bench/vae.py --no-rollouts > $r/vae-gpu.json
  ;;
bench)
  run 60 plant
  run 50 step_latency
  run 120 closed_loop
  run 35 mpc
  run 40 sweeps
  BENCH_VAE_PARTIAL=$r/vae-partial.json timeout 35 python3 bench/vae.py --no-rollouts > $r/vae-gpu.json
  ;;&
bench|search)
  timeout "${SEARCH_S:-110}" python3 - "$r" <<'PY'
import json, sys, maic_jax
from maic_jax import precision
precision.configure()
import jax
import bench.sweeps as s
r = s.gain_search_time(10_000, chunk=2500)
r.update(device_kind=jax.devices()[0].device_kind, platform=jax.default_backend())
open(f"{sys.argv[1]}/gain_search_10k-gpu.json", "w").write(json.dumps(r, indent=2, default=float))
print(r)
PY
  ;;
mvae)
  d=/tmp/images_50k.npz
  ( time timeout 200 python3 train/make_image_data.py --n 50000 --out $d ) 2>&1 | tail -5
  timeout 260 python3 train/train_mvae.py --config full --data $d --out "$out/mvae-full" --no-progress
  BENCH_VAE_PARTIAL=$r/vae-full-partial.json timeout 90 python3 bench/vae.py --checkpoint="$out/mvae-full" > $r/vae_full-gpu.json
  ;;
esac
echo "== done $(date +%T)"
tar czf "$out/results-$part.tgz" -C "$r" .
