#!/usr/bin/env bash
# The GPU checks of chdlite in one command, for a session that is lent a GPU machine for a few
# minutes (its image has CUDA PyTorch and Python 3.12 but not pymunk or gymnasium).
#
# Once, on the CPU machine, in the repository root (the wheels are ignored, not committed):
#   echo /.whl/ >> .git/info/exclude
#   python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
#     -d .whl pymunk==7.4.0 gymnasium==1.4.0 farama-notifications cffi==2.1.1 pycparser==3.12
# then run this with carry [".whl"]:  bash benchmarks/gpu_session.sh   (about 3-5 minutes)
#
# DEVICE=cpu bash benchmarks/gpu_session.sh is a dry run of the script itself on any machine.
# Output goes to stdout and, where $OUT is set, to $OUT/*.txt.
set -uo pipefail
DEVICE=${DEVICE:-cuda}
PY=${PYTHON:-python3}
OUTDIR=${OUT:-/tmp/chdlite-gpu}
mkdir -p "$OUTDIR"
export PYTHONUNBUFFERED=1
if [ -d .whl ] && ! $PY -c "import pymunk, gymnasium" 2>/dev/null; then
  $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl || exit 1
  export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
$PY -c "import torch, sys; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), sys.version.split()[0])"
[ "$DEVICE" = cpu ] || nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv 2>/dev/null

rc=0
# 1. correctness first: CHD's two-stream round against serial, and every planner against the CPU
$PY benchmarks/cuda_check.py --device "$DEVICE" --seeds 3 2>&1 | tee "$OUTDIR/cuda_check.txt" || rc=1
# 2. the latencies (Table 3's comparison), default networks and an HL as costly as the LL
$PY benchmarks/plan_latency.py --device "$DEVICE" --plans 20 2>&1 | tee "$OUTDIR/latency_default.txt" || rc=1
$PY benchmarks/plan_latency.py --device "$DEVICE" --plans 20 --balanced 2>&1 | tee "$OUTDIR/latency_balanced.txt" || rc=1
# 3. the same machine's CPU, so that the two are compared on one host
$PY benchmarks/plan_latency.py --device cpu --plans 10 2>&1 | tee "$OUTDIR/latency_default_cpu.txt" || rc=1
exit $rc
