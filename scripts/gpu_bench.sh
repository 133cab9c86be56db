#!/usr/bin/env bash
# The GPU measurements of docs/performance.md in one device call, in priority order, each step bounded so the
# call ends inside its limit with what it has (results under $OUT):
#
#   bash scripts/gpu_bench.sh                    # env ant; BUDGET_S=585 seconds in all
#   ENV=humanoid BUDGET_S=400 bash scripts/gpu_bench.sh
#   PYTHON=.venv/bin/python ENV=reacher1d BUDGET_S=150 JAX_PLATFORMS=cpu bash scripts/gpu_bench.sh   # a dry run here
#   BASELINE_SRC=old/src bash scripts/gpu_bench.sh   # also an older tree's phases, for a before/after
#   QUICK=1 BUDGET_S=330 bash scripts/gpu_bench.sh   # a short call: the paper-scale run, then bench.py --profile
#                                                    # (no cache)
#   BENCH_ARGS=--smoke TRAIN_ARGS=budget=smoke DET_ARGS="--batch 8 --steps 20" ENV=reacher1d ...
#                                                    # every step at test sizes (tests/test_gpu_bench_script.py)
#   STEPS="determinism bench_variants bench_pd" bash scripts/gpu_bench.sh   # only these steps (names below)
#
# 1. scripts/bench.py (raw physics, PGPE and PPO phases, ratios, compile times, memory, and a profile of the
#    PPO rollouts: bench_$ENV_profile.md), persistent cache cold
# 2. a paper-scale `evoctl train env=$ENV lowlevel=mlp` (wall_s in its summary.json), cache cold
# 3. BASELINE_SRC's phases (bench.py --no-raw), when given
# 4. scripts/determinism.py: is the raw physics the same in two processes (determinism), and under
#    XLA_FLAGS=--xla_gpu_deterministic_ops=true (determinism_ops)?
# 5. A/Bs in one process: the high-level step's substep scan unrolled by each of UNROLLS (default 2: the PGPE
#    and PPO phases), and the PPO phase with each of PPO_VARIANTS (default: no start pool, the full carry, and
#    its rollouts' scan unrolled 4, ppo.substep_unroll), and both phases with BiLevelEnv.lean_carry (the PPO
#    phase's is on by default: ppo.lean_carry)
# 6. bench.py under XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL (bench_cmdbuf, raw rates
#    included: the loops as CUDA graphs, launched once per loop, not per kernel), then --no-raw under
#    --xla_gpu_deterministic_ops=true (bench_detops: what reproducibility costs), then under
#    --xla_gpu_triton_gemm_any=true; GPU flags, so these are skipped without nvidia-smi
# 7. the PPO phase with the `pd` low level (bench.py --lowlevel pd --no-raw: no MLP in the bi-level step)
# 8. the same training at seed 1: the persistent cache warm
#
# Everything is written under W (WORK, or a fresh scratch folder); $OUT gets a few files, since the device
# machine returns at most 8: the bench tables and steps.txt (each step's exit status and time, the runs'
# wall_s), refreshed after every step so that a call cut short still returns what was done, and at the end
# gpu_bench.tgz with every log, the JSON and each run directory less its checkpoints.
set -u
t0=$(date +%s)  # BUDGET_S counts from here, the install included
OUT=${OUT:-gpu_bench}; ENV=${ENV:-ant}; BUDGET_S=${BUDGET_S:-585}; PY=${PYTHON:-python3}
read -ra bench_args <<< "${BENCH_ARGS:-}"; read -ra train_args <<< "${TRAIN_ARGS:-}"  # extra words for each
read -ra det_args <<< "${DET_ARGS:-}"; unrolls=(); for n in ${UNROLLS-2}; do unrolls+=(--substep-unroll "$n"); done
ppo_variants=(); for v in ${PPO_VARIANTS-start_pool=false lean_carry=false substep_unroll=4}; do ppo_variants+=(--ppo-variant "$v"); done
STEPS=${STEPS:-}  # empty: every step
W=${WORK:-$(mktemp -d)}
mkdir -p "$OUT" "$W"
source "$(dirname "$0")/gpu_common.sh"
step() {  # step <name> <min seconds left> <command...>: runs it bounded by the time left, logs to $W/<name>.log
  local name=$1 need=$2; shift 2
  if [ -n "$STEPS" ] && [[ " $STEPS " != *" $name "* ]]; then return; fi
  if [ "$(left)" -lt "$need" ]; then echo "$name: skipped, $(left) s left"; return; fi
  timeout "$(left)" "$@" > "$W/$name.log" 2>&1
  echo "$name: rc $? at $(($(date +%s) - t0)) s" | tee -a "$W/steps.log"
  # what is done so far into $OUT now: a call cut short by the device's limit still returns it
  cp "$W"/bench_*.md "$OUT"/ 2>/dev/null
  { cat "$W/steps.log"; grep -H '"wall_s"\|"eval/return"' "$W"/runs/*/summary.json; tail -n 3 "$W"/determinism*.log
  } > "$OUT/steps.txt" 2>/dev/null
}
train=("$PY" -m evoctl train env="$ENV" lowlevel=mlp "${train_args[@]}")  # the paper-scale EvoControl run, then seed= and its dir
if [ -n "${QUICK:-}" ]; then  # a short call: the paper-scale run first (its metrics.csv has both phases' rates)
  step train_cold 60 "${train[@]}" seed=0 hydra.run.dir="$W/runs/$ENV-mlp-seed0"
  step bench 60 "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --out "$W/bench_$ENV" --profile
else
  step bench 120 "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --out "$W/bench_$ENV" --cache-dir "$EVOCTL_COMPILATION_CACHE" \
    --profile
  step train_cold 60 "${train[@]}" seed=0 hydra.run.dir="$W/runs/$ENV-mlp-seed0"
  if [ -n "${BASELINE_SRC:-}" ]; then
    step bench_baseline 100 env PYTHONPATH="$BASELINE_SRC:$PWD/.site" \
      "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --no-raw --out "$W/bench_${ENV}_baseline"
  fi
  det=("$PY" scripts/determinism.py --env "$ENV" "${det_args[@]}")
  step determinism 40 "${det[@]}"
  step determinism_ops 40 "${det[@]}" --xla-flags=--xla_gpu_deterministic_ops=true
  # reads the cache step 1 wrote: its plain phases are step 1's (their compile s: from the cache), the same-process
  # baseline of the variants
  step bench_variants 130 "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --no-raw "${unrolls[@]}" --lean-carry \
    "${ppo_variants[@]}" --out "$W/bench_${ENV}_variants" --cache-dir "$EVOCTL_COMPILATION_CACHE"
  if command -v nvidia-smi > /dev/null; then  # GPU flags
    step bench_cmdbuf 100 env XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL \
      "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --out "$W/bench_${ENV}_cmdbuf"  # the raw rates too
    step bench_detops 80 env XLA_FLAGS=--xla_gpu_deterministic_ops=true \
      "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --no-raw --out "$W/bench_${ENV}_detops"
    step bench_triton 80 env XLA_FLAGS=--xla_gpu_triton_gemm_any=true \
      "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --no-raw --out "$W/bench_${ENV}_triton"
  fi
  step bench_pd 60 "$PY" scripts/bench.py "${bench_args[@]}" --env "$ENV" --lowlevel pd --no-raw --out "$W/bench_${ENV}_pd"
  step train_warm 60 "${train[@]}" seed=1 hydra.run.dir="$W/runs/$ENV-mlp-seed1"
fi
cat "$W"/*.md 2>/dev/null
grep -h '"wall_s"\|"eval/return"' "$W"/runs/*/summary.json 2>/dev/null
cat "$W"/gpu.txt; cp "$W"/bench_*.md "$OUT"/ 2>/dev/null  # the JSON is in the .tgz (8 files come back)
tar czf "$OUT/gpu_bench.tgz" --exclude=checkpoints --exclude='*_trace' -C "$W" .
ls "$OUT"
