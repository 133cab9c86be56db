"""How many operations XLA compiles into one simulator step: the raw env step's (bench.py's raw-physics scan)
against the bi-level substep's (the high-level step's loop body: the low-level controller, the env step, and
the freeze past the episode's end), counted in the optimized HLO of the two loop bodies on this device.

    python scripts/step_ops.py --env ant --lowlevel mlp     # about a minute on a CPU
    python scripts/step_ops.py --env ant --batch 1024       # on a GPU: its own fusion decisions

On a GPU each operation counted (a fusion, a copy, a custom call such as a cuBLAS or cuSOLVER routine) is
about one kernel launch, and the PPO rollouts at 1024 envs are bound by launches (docs/performance.md: the
card busy a third to a half of their span). The ops a bi-level substep adds to the raw step are what a change
to it can remove; this counts them without a GPU, on the CPU's compile (whose fusions differ from a GPU's in
detail: a candidate found here is still measured on the card). An op inside a nested loop (MJX's solver
iterations) counts once, as the loop does. Prints a table of the ops by kind (a fusion by the op at its
root), the raw step's, the substep's, their difference, and the substep's with BiLevelEnv.lean_carry (which
carries through the scan only the MJX leaves a step reads); --out also writes it as JSON.

The raw step's program returns only the final rewards, so XLA drops from its loop every MJX field that no
later step reads; the bi-level step returns the whole state, whose ~100 leaves the plain scan carries
and writes out on every simulator step.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

# not kernels: tuple plumbing, constants and layout-free reshapes
NOT_LAUNCHED = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}


def _opcode(instruction: str) -> str:
    """The opcode of an HLO instruction line: `%x = f32[4]{0} add(...)`, `%w = (s32[], f32[2]) while(...)`."""
    rhs = instruction.split(" = ", 1)[1]
    rest = rhs.split(" ", 1)[1]
    if rhs.startswith("("):  # a tuple type, spaces inside: what follows its closing parenthesis
        depth = 0
        for end, char in enumerate(rhs):
            depth += (char == "(") - (char == ")")
            if depth == 0:
                rest = rhs[end + 1 :].lstrip()
                break
    return rest.split("(", 1)[0]


def _computations(hlo: str) -> tuple[dict[str, list[str]], dict[str, str]]:
    """Each computation's instruction lines, and the opcode of its root."""
    bodies: dict[str, list[str]] = {}
    roots: dict[str, str] = {}
    name = None
    for line in hlo.splitlines():
        if line and not line.startswith((" ", "}")) and line.rstrip().endswith("{"):
            name = "ENTRY" if line.startswith("ENTRY") else line.split()[0].lstrip("%")
            bodies[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None and " = " in line:
            bodies[name].append(line)
            if line.lstrip().startswith("ROOT "):
                roots[name] = _opcode(line.replace("ROOT ", "", 1))
    return bodies, roots


def step_ops(hlo: str) -> collections.Counter:
    """The launched ops of the largest loop body in `hlo` (the step scan's: the solver's loops inside it are
    smaller), by kind."""
    bodies, roots = _computations(hlo)
    loops = [
        re.search(r"body=%?([\w.\-]+)", line).group(1)
        for lines in bodies.values()
        for line in lines
        if _opcode(line) == "while"
    ]
    if not loops:
        raise SystemExit("no loop in the compiled program: nothing to count")
    kinds = []
    for body in loops:
        counted = collections.Counter()
        for line in bodies[body]:
            op = _opcode(line)
            if op == "fusion":
                called = re.search(r"calls=%?([\w.\-]+)", line).group(1)
                counted[f"fusion: {roots.get(called, '?')}"] += 1
            elif op not in NOT_LAUNCHED:
                counted[op] += 1
        kinds.append(counted)
    return max(kinds, key=lambda c: sum(c.values()))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="ant")
    parser.add_argument("--lowlevel", default="mlp")
    parser.add_argument("--batch", type=int, default=64, help="envs: the HLO's op count hardly depends on it")
    parser.add_argument("--out", default=None, help="also write the counts as JSON here")
    args = parser.parse_args()

    sys.path.insert(0, str(Path(__file__).parent))
    from bench import random_action_rollout

    from evoctl.config import EnvConfig, LowLevelConfig, TrainConfig
    from evoctl.train import Trainer

    trainer = Trainer(TrainConfig(env=EnvConfig(name=args.env), lowlevel=LowLevelConfig(name=args.lowlevel)))
    bilevel, env = trainer.bilevel, trainer.bilevel.env
    key = jax.random.PRNGKey(0)
    raw_program = jax.jit(lambda k: random_action_rollout(env, args.batch, bilevel.substeps)(k).reward)
    raw = step_ops(raw_program.lower(key).compile().as_text())
    sim = jax.vmap(env.reset)(jax.random.split(key, args.batch))
    actions = jnp.zeros((args.batch, bilevel.hl_action_size))
    params = bilevel.controller.init(key)
    hl_step = jax.jit(jax.vmap(bilevel.hl_step, in_axes=(0, 0, None, None)))
    substep = step_ops(hl_step.lower(sim, actions, params, jnp.float32(0.5)).compile().as_text())
    lean_bilevel = dataclasses.replace(bilevel, lean_carry=True)
    lean_step = jax.jit(jax.vmap(lean_bilevel.hl_step, in_axes=(0, 0, None, None)))
    lean = step_ops(lean_step.lower(sim, actions, params, jnp.float32(0.5)).compile().as_text())

    device = jax.devices()[0]
    print(
        f"{args.env}, lowlevel {args.lowlevel}, {args.batch} envs, {device.device_kind} ({device.platform})"
    )
    print("\n| ops per simulator step | raw step | bi-level substep | difference | with lean_carry |")
    print("|---|---:|---:|---:|---:|")
    totals = raw.total(), substep.total(), substep.total() - raw.total(), lean.total()
    print("| **all** | {} | {} | {:+d} | {} |".format(*totals))
    for kind in sorted(raw.keys() | substep.keys() | lean.keys(), key=lambda k: (raw[k] - substep[k], k)):
        if not raw[kind] == substep[kind] == lean[kind]:
            print(
                f"| {kind} | {raw[kind]} | {substep[kind]} | {substep[kind] - raw[kind]:+d} | {lean[kind]} |"
            )
    if args.out:
        record = {
            "env": args.env,
            "lowlevel": args.lowlevel,
            "batch": args.batch,
            "device_kind": device.device_kind,
            "raw_step": dict(raw),
            "bilevel_substep": dict(substep),
            "bilevel_substep_lean_carry": dict(lean),
        }
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
