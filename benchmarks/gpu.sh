#!/bin/bash
# The GPU check, at most about 5 minutes: sim_bench at E = 4096, train_bench's mfsjax side (VMAS
# + sbx are left out where they are not installed) and mfs_bench at E = 1024, each under its own
# time limit, JSON and the card's name into $OUT (default benchmarks/results/gpu). Needs JAX for
# CUDA (pip install -U "jax[cuda12]"); it refuses to run on a CPU backend.
set -u
python -c "import jax, sys; sys.exit(jax.default_backend() != 'gpu')" \
  || { echo "no GPU backend: jax.default_backend() is not 'gpu'"; exit 1; }
out=${OUT:-benchmarks/results/gpu}
mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt"
timeout 100 python -m benchmarks.sim_bench --envs 4096 --no-numpy --no-fidelity-cost \
  --out "$out/sim_bench.json"
timeout 80 python -m benchmarks.train_bench --rounds 1 --cycles 3 --out "$out/train_bench.json"
timeout 110 python -m benchmarks.mfs_bench --envs 1024 --cycles 3 --out "$out/mfs_bench.json"
