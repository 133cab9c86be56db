# Sourced by gpu_bench.sh and gpu_results.sh, after they set t0, BUDGET_S and W (their scratch folder):
# the carried wheels on the device machine (../shared/device/README.md), the source tree on PYTHONPATH, the
# persistent compilation cache, the card's name into $W/gpu.txt, and `left` (seconds of BUDGET_S left).
if [ -d .whl ] && command -v nvidia-smi > /dev/null; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target .site .whl/*.whl || exit 1
fi
export PYTHONPATH=$PWD/src:$PWD/.site${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
export EVOCTL_COMPILATION_CACHE=${EVOCTL_COMPILATION_CACHE:-/tmp/evoctl_xla_cache}
if command -v nvidia-smi > /dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$W/gpu.txt" 2>&1
else
  echo "no nvidia-smi: not a GPU machine" > "$W/gpu.txt"
fi
left() { echo $((BUDGET_S - ($(date +%s) - t0))); }
