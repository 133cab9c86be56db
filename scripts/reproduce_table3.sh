#!/usr/bin/env bash
# The paper's Table 3 protocol as one sweep: envs x methods x 3 training seeds at budget=paper, then
# `evoctl eval` with 128 episodes per trained policy (SPEC §6). Normalized scores land in <out>/eval.
#
#   scripts/reproduce_table3.sh                                   # everything (a GPU job: see the cost below)
#   scripts/reproduce_table3.sh --envs ant,safety_reacher --methods mlp,pd,torque
#   scripts/reproduce_table3.sh --budget small --envs reacher1d   # the same protocol on a CPU, in minutes
#
# Cost on one GPU: each run is one `evoctl train` job. Measured on an H100 (docs/performance.md): a
# paper-scale ant EvoControl run trains in 123 s with a cold compilation cache and 86 s warm (the paper
# reports about an hour per run); the baselines skip PGPE, 97% of EvoControl's simulator steps, so they cost
# mostly compilation. Other envs scale with their raw physics rate (hopper 2.0 M and halfcheetah 1.3 M steps/s
# at 8192 envs against ant's 11.8 M: their PGPE takes ~4-7 min). 14 envs x 10 methods x 3 seeds is 420 runs,
# roughly 10-20 GPU-hours (an estimate from those figures, not measured): pick subsets, or spread the
# sweep over a cluster with hydra/launcher=slurm_gpu (docs/scaling.md).
#
# Options: --envs (default: all 14), --methods (all 10), --seeds (0,1,2), comma-separated; --budget (paper),
# --episodes (128), --out (table3/<date and time>). Any other word goes to `evoctl train` as a Hydra
# override (e.g. pgpe.pop_size=256). EVOCTL names the command (default evoctl).
#
# The same command with the same --out goes on after an interruption: the runs that finished are skipped,
# those cut off resume from their latest checkpoint (resume=auto), and the eval is written again over all.
set -euo pipefail

envs="ant,halfcheetah,hopper,humanoid,humanoidstandup,inverted_pendulum,inverted_double_pendulum,pusher,reacher,swimmer,walker2d,reacher1d,safety_reacher,safety_halfcheetah"
methods="mlp,mlp_joint,mlp_error,mlp_target,pd,pd_delta,pd_velocity,pd_kp,torque,torque_500hz"
seeds="0,1,2"
budget="paper"
episodes=128
out="table3/$(date +%Y-%m-%d_%H-%M-%S)"
extra=()

while (($#)); do
  case "$1" in
    --envs) envs="$2"; shift 2 ;;
    --methods) methods="$2"; shift 2 ;;
    --seeds) seeds="$2"; shift 2 ;;
    --budget) budget="$2"; shift 2 ;;
    --episodes) episodes="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) sed -n '2,/^set /p' "$0" | sed -e '$d' -e 's/^# \{0,1\}//'; exit 0 ;;
    *) extra+=("$1"); shift ;;  # passed to evoctl train as Hydra overrides
  esac
done

EVOCTL=${EVOCTL:-evoctl}
rc=0  # a failed job ends the sweep (Hydra's); the eval still scores the runs there are, and the status says so
$EVOCTL train -m "env=$envs" "lowlevel=$methods" "seed=$seeds" "budget=$budget" \
  "hydra.sweep.dir=$out/runs" resume=auto ${extra[@]+"${extra[@]}"} || rc=$?  # (${extra[@]+}: bash < 4.4)
$EVOCTL eval "runs=$out/runs" "episodes=$episodes" "out=$out/eval" overwrite=true || rc=$?
cat "$out/eval/table.md" 2> /dev/null || true
exit "$rc"
