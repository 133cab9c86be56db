#!/usr/bin/env bash
# Paper-scale results in one bounded device call (issue 6, docs/results.md): every env x method at one seed,
# then the next seed, while the time lasts, then `evoctl eval` (128 episodes per policy) over what finished.
#
#   bash scripts/gpu_results.sh                                   # ant,safety_reacher x mlp,pd,torque, seeds 0 1 2
#   ENVS="ant" METHODS="mlp torque" SEEDS="0" BUDGET_S=500 bash scripts/gpu_results.sh
#   PYTHON=.venv/bin/python ENVS=reacher1d METHODS="mlp pd" SEEDS=0 TRAIN_ARGS=budget=smoke EPISODES=16 \
#     JAX_PLATFORMS=cpu bash scripts/gpu_results.sh                # a dry run on a CPU
#
# The eval's time is reserved as it grows: EVAL_S (its start and each env's random reference: by default 20 s +
# 15 s per env of ENVS) plus EVAL_RUN_S per run started (measured on an H100 at 128 episodes: 14-22 s a run). A
# run that would start with less than RUN_S seconds left before that reserve is not started; when a new start
# makes the reserve overtake the runs still going, they are stopped then (SIGTERM; again after 5 s, which a run
# in the middle of a compile obeys at once; SIGKILL after 15 s). A run stopped keeps its latest checkpoint, which
# eval scores as unfinished (n_unfinished in summary.csv, † in table.md). With WORK kept between calls on a warm
# machine (SEEDS=0, then "0 1", then "0 1 2", the same WORK), the eval scores every run in WORK, and those it
# has rolled out before come from its episode cache (docs/evaluation.md); a run that a call cut off left
# unfinished in WORK goes on from its latest checkpoint when its seed is asked for again (resume=auto), and a
# complete one is not started, and counts 3 s in the reserve where the eval's episode cache holds it (in
# session 31, on an H100, an eval of 9 runs, 6 of them cached, took 32 s; before, the complete runs of
# SEEDS="0 1" held back 4 of seed 1's six), EVAL_RUN_S where it does not. The cache is keyed by the code too:
# a call with other evoctl sources rolls every run out again, beyond this reserve. $OUT gets table.md,
# summary.csv, aggregate.csv, differences.csv, episodes.csv, scores.png, curves.png and results.tgz (every log
# and run directory less its checkpoints, curves.csv in its eval/): the device machine returns at most 8 files.
# results.tgz is written again as each training ends, and the eval's files as it ends, so a call cut off at its
# wall limit still returns the runs that finished. An eval that fails or runs out of time leaves none of its
# files (no earlier call's table passes for this one's), and the script's exit status is the eval's.
#
# JOBS (default 2) trainings run at once, each its own process on the one GPU, allocating as it needs up to
# 0.9 / JOBS of its memory: one run's compilation (host CPUs) and host work then overlap another's GPU work,
# and seed 0 of every env x method compiles in parallel (the seeds after it compile from the persistent cache).
set -u
t0=$(date +%s)  # BUDGET_S counts from here, the install included
OUT=${OUT:-gpu_results}; BUDGET_S=${BUDGET_S:-585}; PY=${PYTHON:-python3}
ENVS=${ENVS:-ant safety_reacher}; METHODS=${METHODS:-mlp pd torque}; SEEDS=${SEEDS:-0 1 2}
read -ra env_list <<< "$ENVS"
RUN_S=${RUN_S:-60}; EVAL_S=${EVAL_S:-$((20 + 15 * ${#env_list[@]}))}; EVAL_RUN_S=${EVAL_RUN_S:-25}
EPISODES=${EPISODES:-128}; TRAIN_ARGS=${TRAIN_ARGS:-}; JOBS=${JOBS:-2}
[[ $JOBS =~ ^[1-9][0-9]*$ ]] || { echo "JOBS must be a positive integer, got '$JOBS'"; exit 2; }
W=${WORK:-$(mktemp -d)}
mkdir -p "$OUT" "$W/runs"
rm -f "$W"/*.pid  # a kept WORK's: those processes are gone
# A kept WORK's runs: those its eval has rolled out before come from its episode cache (3 s each); the others,
# an earlier eval's that failed or ran out of time, are rolled out again (EVAL_RUN_S each)
cached=0; uncached=0
for dir in "$W"/runs/*/; do
  [ -d "$dir" ] || continue
  if grep -qF "/runs/$(basename "$dir")," "$W/eval/episode_cache.csv" 2> /dev/null; then
    cached=$((cached + 1))
  else
    uncached=$((uncached + 1))
  fi
done
if [ $((cached + uncached)) -gt 0 ]; then
  echo "runs already in WORK: $((cached + uncached)), $cached of them in the eval's cache"
fi
source "$(dirname "$0")/gpu_common.sh"
# Each training's share of the GPU's memory (the eval after them runs alone, uncapped); a fraction already set
# under either of JAX's names is kept (setting both is an error).
memory=()
if [ -z "${XLA_PYTHON_CLIENT_MEM_FRACTION:-}${XLA_CLIENT_MEM_FRACTION:-}" ]; then
  memory=(XLA_PYTHON_CLIENT_MEM_FRACTION="$(awk "BEGIN {print 0.9 / $JOBS}")")
fi
snapshot() {  # results.tgz of $W (no checkpoints), replaced whole; one at a time (the trainings end in parallel)
  (
    command -v flock > /dev/null && flock 9
    tar czf "$OUT/results.part" --exclude=checkpoints --exclude='*.pid' --exclude=snapshot.lock -C "$W" . \
      2> /dev/null  # "file changed as we read it": a run still going; the rest is whole
    mv -f "$OUT/results.part" "$OUT/results.tgz"
  ) 9> "$W/snapshot.lock"
}
train() {  # train <name> <seconds> <overrides...>: one run, its log in $W/<name>.log, a line when it ends
  local name=$1 seconds=$2; shift 2
  env XLA_PYTHON_CLIENT_PREALLOCATE=false "${memory[@]}" timeout -k 10 "$seconds" "$PY" -m evoctl train "$@" \
    resume=auto hydra.run.dir="$W/runs/$name" > "$W/$name.log" 2>&1 &
  echo $! > "$W/$name.pid"  # timeout's pid: a SIGTERM to it reaches the training
  wait $!
  echo "$name: rc $? at $(($(date +%s) - t0)) s"
  rm -f "$W/$name.pid"
  snapshot
}
started=0; stopping=0; stage=0
reserve() {  # reserve [n]: the eval's time for the runs started so far (+ n more)
  echo $((EVAL_S + EVAL_RUN_S * (started + uncached + ${1:-0}) + 3 * cached))
}
signal_runs() {  # signal_runs <signal>: every training still going (its timeout's pid file): TERM to timeout,
  # which passes it on; KILL to its process group (timeout leads one: the training is in it), as timeout dies
  local pid
  compgen -G "$W/*.pid" > /dev/null || return 0
  for pid in $(cat "$W"/*.pid); do
    if [ "$1" = KILL ]; then kill -KILL -- "-$pid"; else kill "-$1" "$pid"; fi
  done 2>/dev/null
}
wait_for() {  # wait_for <n>: until at most n trainings run, stopping them all once the eval's reserve is due
  while [ "$(jobs -rp | wc -l)" -gt "$1" ]; do
    if [ "$stage" -eq 0 ] && [ "$(left)" -le "$(reserve)" ] && compgen -G "$W/*.pid" > /dev/null; then
      echo "stopping the runs still going at $(($(date +%s) - t0)) s: the eval of $started runs needs $(reserve) s"
      stopping=$(date +%s); stage=1; signal_runs TERM
    elif [ "$stage" -eq 1 ] && [ $(($(date +%s) - stopping)) -ge 5 ]; then
      stage=2; signal_runs TERM  # a second one: a run inside a compile quits at once
    elif [ "$stage" -eq 2 ] && [ $(($(date +%s) - stopping)) -ge 15 ]; then
      stage=3; signal_runs KILL
    fi
    sleep 1
  done
}
for seed in $SEEDS; do
  for env in $ENVS; do
    for method in $METHODS; do
      wait_for $((JOBS - 1))
      name=$env-$method-seed$seed
      # complete in a kept WORK, whatever TRAIN_ARGS it ran with (one WORK per variant): its eval is in the
      # reserve already (cached or uncached, above)
      if [ -f "$W/runs/$name/summary.json" ]; then
        echo "$name: complete in WORK, not started"; continue
      fi
      avail=$(($(left) - $(reserve 1)))
      if [ "$avail" -lt "$RUN_S" ]; then echo "$name: not started, $(left) s left"; continue; fi
      started=$((started + 1))
      # shellcheck disable=SC2086  # TRAIN_ARGS: Hydra overrides, one word each
      train "$name" "$avail" env="$env" lowlevel="$method" seed="$seed" $TRAIN_ARGS &
    done
  done
done
wait_for 0
snapshot
eval_files=(table.md summary.csv aggregate.csv differences.csv episodes.csv scores.png curves.png)
for f in "${eval_files[@]}"; do rm -f "$W/eval/$f" "$OUT/$f"; done  # a kept WORK's: an earlier call's table
eval_s=$(($(left) - 5)); [ "$eval_s" -ge 1 ] || eval_s=1  # 5 s kept for the copy; timeout 0 would mean none
timeout "$eval_s" "$PY" -m evoctl eval runs="$W/runs" episodes="$EPISODES" out="$W/eval" overwrite=true \
  > "$W/eval.log" 2>&1
eval_rc=$?
echo "eval: rc $eval_rc at $(($(date +%s) - t0)) s"
if [ "$eval_rc" -eq 0 ]; then
  for f in "${eval_files[@]}"; do cp "$W/eval/$f" "$OUT/" 2> /dev/null; done
fi
snapshot
cat "$W/gpu.txt" "$W/eval/table.md" 2> /dev/null
for f in "$W"/runs/*/summary.json; do
  [ -f "$f" ] && echo "$(basename "$(dirname "$f")"): $(grep -h '"wall_s"' "$f")"
done
ls "$OUT"
exit "$eval_rc"
