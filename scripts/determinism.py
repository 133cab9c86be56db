"""Does an env's physics give the same numbers in two processes? The raw physics rate's program (bench.py's
`random_action_rollout`: a jitted scan of random-action steps) from a fixed key, in several fresh processes
at once; prints each process's checksum of the final observations and rewards (a difference at any step
carries into them) and its rate (indicative only: the processes share the device).

    python scripts/determinism.py --env ant                          # 2 processes, XLA_FLAGS as they are
    python scripts/determinism.py --env ant --xla-flags=--xla_gpu_deterministic_ops=true

On a CPU the processes agree bit for bit. On a GPU, XLA's scatter-adds (MJX's constraint assembly) use atomics
whose order varies from run to run, and its autotuner may pick other GEMM kernels in another process: the
checksums can differ from the first step on, and a contact-rich task's chaos grows that into another
training (docs/performance.md, "Reproducibility on the GPU").
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time


def checksum(*arrays) -> str:
    return hashlib.sha256(b"".join(a.tobytes() for a in arrays)).hexdigest()[:16]


def one_process(env_name: str, batch: int, steps: int) -> dict:
    import jax
    import numpy as np
    from bench import random_action_rollout  # scripts/ is on sys.path: this script's folder

    from evoctl.envs.registry import make_env

    final_state = random_action_rollout(make_env(env_name), batch, steps)

    @jax.jit
    def rollout(key):
        state = final_state(key)
        return state.obs, state.reward

    compiled = rollout.lower(jax.random.PRNGKey(0)).compile()
    jax.block_until_ready(compiled(jax.random.PRNGKey(0)))
    t0 = time.perf_counter()
    obs, reward = (np.asarray(x) for x in compiled(jax.random.PRNGKey(0)))
    seconds = time.perf_counter() - t0
    again = (np.asarray(x) for x in compiled(jax.random.PRNGKey(0)))  # the same program once more, in-process
    return {
        "device": jax.devices()[0].device_kind,
        "checksum": checksum(obs, reward),  # every bit
        "same_call_again": checksum(*again) == checksum(obs, reward),
        "mean_last_reward": float(reward.mean()),
        "sim_steps_per_s": batch * steps / seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="ant")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=500, help="simulator steps of the scan")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--xla-flags", default=None, help="appended to XLA_FLAGS in each process")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(one_process(args.env, args.batch, args.steps)))
        return
    env = dict(os.environ)
    if args.xla_flags:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {args.xla_flags}".strip()
    command = [sys.executable, __file__, "--child", "--env", args.env, "--batch", str(args.batch)]
    command += ["--steps", str(args.steps)]
    # The processes run at once (their compiles overlap), each taking device memory as it needs it, not 75%.
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    children = [
        subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(args.processes)
    ]
    results = []
    for i, child in enumerate(children):
        stdout, stderr = child.communicate()
        if child.returncode != 0:
            for other in children:
                other.kill()
            sys.exit(f"process {i} failed:\n{stderr[-2000:]}")
        results.append(json.loads(stdout.strip().splitlines()[-1]))
        print(f"process {i}: {results[-1]}", flush=True)
    same = len({r["checksum"] for r in results}) == 1 and all(r["same_call_again"] for r in results)
    flags = env.get("XLA_FLAGS", "")
    print(f"{args.env} x {args.batch} envs x {args.steps} steps, XLA_FLAGS={flags!r}: ", end="")
    print("the same in every process and call" if same else "processes or calls DIFFER")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
