#!/usr/bin/env bash
# The test suite and the benchmarks on a CUDA machine, in under 10 minutes (one H100/H200,
# 16 cores). Results: $OUT/pytest.txt, $OUT/bench_fp32.jsonl, $OUT/bench_fast.jsonl and, when
# there is time left, $OUT/bench_compile.jsonl (train-step under torch.compile).
#
#   benchmarks/run_gpu.sh                 # OUT=benchmarks/results-gpu, PY=.venv/bin/python
#   OUT=/tmp/res PY=python benchmarks/run_gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-benchmarks/results-gpu}
mkdir -p "$OUT"
"$PY" -c "import torch, sys; ok = torch.cuda.is_available(); print(torch.__version__, torch.cuda.get_device_name() if ok else 'no CUDA device'); sys.exit(0 if ok else 1)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true

start=$(date +%s)
# the whole suite (CPU golden checks included); -x stops at the first failure
timeout 330 "$PY" -m pytest -q -x -p no:cacheprovider tests 2>&1 | tee "$OUT/pytest.txt" | tail -3
echo "tests: $(( $(date +%s) - start )) s"

# every benchmark in both modes, on the GPU (a fresh subprocess each; peak_cuda_mb from
# torch.cuda.max_memory_allocated), 5 timed runs after one warm-up
for mode in fp32 fast; do
    rm -f "$OUT/bench_$mode.jsonl"
    timeout 120 "$PY" benchmarks/bench.py all --device cuda --mode "$mode" --repeats 5 \
        --out "$OUT/bench_$mode.jsonl" > /dev/null
    "$PY" - "$OUT/bench_$mode.jsonl" <<'PYEOF'
import json, sys
for line in open(sys.argv[1]):
    r = json.loads(line)
    print(f"{r['mode']:5s} {r['bench']:16s} batch {r['batch']}: median {r['median_s']:.4f} s "
          f"(min {r['min_s']:.4f}, max {r['max_s']:.4f}), peak_cuda_mb {r.get('peak_cuda_mb')}")
PYEOF
done
# torch.compile of the training loss (fp32), in whatever is left of the 10 minutes
left=$(( 570 - ($(date +%s) - start) ))
if [ "$left" -gt 60 ]; then
    timeout "$left" "$PY" benchmarks/bench.py train-step --device cuda --compile --repeats 5 \
        --out "$OUT/bench_compile.jsonl" > /dev/null || echo "compile: failed or over ${left} s"
fi
echo "total: $(( $(date +%s) - start )) s"
