"""Throughput of evoctl's phases against the raw MJX physics rate, on the current device (SPEC §7).

    python scripts/bench.py --env ant                       # GPU: PGPE batch 512 x 16 = 8192, PPO batch 1024
    python scripts/bench.py --smoke                         # CPU, seconds: reacher1d, tiny batches (CI)

For one env, in one process: (a) the raw physics rate (the env's own step under random actions, one jitted
scan over an episode) at the PGPE and PPO batch sizes; (b) evoctl's PGPE phase (ask, the bi-level rollout of
every individual with the MLP low level and the frozen high level, tell) and PPO phase (rollouts + updates)
at the same batches; (c) the ratios (b)/(a); (d) compile times (cold, or warm with the persistent cache of
--cache-dir; the env's physics is traced once per process, so only the first phase that steps the env, the
raw rate or with --no-raw an evoctl phase, counts that trace in its compile time); (e) peak device memory.
Also the PPO phase's rollouts alone (the same policy and env steps, no GAE or SGD), so the table says how much
of the PPO phase is learning rather than physics. Writes JSON and a Markdown table (--out).
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import yaml

from evoctl import checkpoint, sharding

if TYPE_CHECKING:
    from evoctl.config import TrainConfig
    from evoctl.train import Trainer


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    return out, time.perf_counter() - t0


def _best_time(compiled, *args, repeats: int) -> float:
    """Seconds of the fastest of `repeats` calls of compiled(*args), after one warm-up call."""
    return min([_timed(compiled, *args)[1] for _ in range(repeats + 1)][1:])


def random_action_rollout(env, batch: int, steps: int):
    """key -> the final State of `batch` envs reset from `key` and stepped `steps` times by env.step alone,
    each action uniform in [-1, 1] (not jitted: callers jit what they read of it). The raw physics rate's
    program, and scripts/determinism.py's."""

    def rollout(key):
        state = jax.vmap(env.reset)(jax.random.split(key, batch))

        def body(state, key_step):
            action = jax.random.uniform(key_step, (batch, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(state, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    return rollout


def raw_physics(env, batch: int, steps: int, repeats: int) -> dict:
    """Simulator steps/s of env.step alone: a jitted scan of `steps` random-action steps over `batch` envs."""
    final_state = random_action_rollout(env, batch, steps)
    rollout = jax.jit(lambda key: final_state(key).reward)
    t0 = time.perf_counter()
    compiled = rollout.lower(jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t0
    _timed(compiled, jax.random.PRNGKey(1))
    times = [_timed(compiled, jax.random.PRNGKey(2 + i))[1] for i in range(repeats)]
    best = min(times)
    return {"batch": batch, "steps": steps, "sim_steps_per_s": batch * steps / best, "compile_s": compile_s}


def pgpe_phase(trainer, state, repeats: int) -> dict:
    cfg = trainer.cfg
    args = (state.pgpe, state.ppo, jnp.float32(0.5))
    t0 = time.perf_counter()
    compiled = type(trainer).pgpe_phase.lower(trainer, *args).compile()
    compile_s = time.perf_counter() - t0
    best_s = _best_time(compiled, *args, repeats=repeats)
    return {
        "batch": cfg.pgpe.pop_size * cfg.pgpe.rollouts,
        "generations": cfg.pgpe.generations,
        "sim_steps_per_s": trainer.pgpe_sim_steps_per_section() / best_s,
        "compile_s": compile_s,
    }


def _compiled_rollouts(trainer, state, updates: int):
    """The PPO phase's rollouts alone, compiled: ppo_state -> (env_state, (dones, steps with a done))."""
    ppo = trainer.ppo

    @jax.jit
    def rollouts(ppo_state):
        def body(env_state, key):
            env_state, traj = ppo.rollout(ppo_state.replace(env_state=env_state), key)
            return env_state, (traj.done.sum(), (traj.done > 0).any(-1).sum())

        return jax.lax.scan(body, ppo_state.env_state, jax.random.split(ppo_state.key, updates))

    return rollouts.lower(state.ppo).compile()


def ppo_rollouts(trainer, state, updates: int, repeats: int) -> tuple[dict, object]:
    """The PPO phase's rollouts alone: `updates` rollouts of the current policy, no GAE, SGD or normalizer.
    Returns (the figures, the compiled rollouts, for `profile_ppo_rollouts`)."""
    cfg = trainer.cfg
    t0 = time.perf_counter()
    compiled = _compiled_rollouts(trainer, state, updates)
    compile_s = time.perf_counter() - t0
    best_s = _best_time(compiled, state.ppo, repeats=repeats)
    _, (dones, steps_with_a_done) = compiled(state.ppo)
    hl_steps = updates * cfg.ppo.num_steps
    figures = {
        "batch": cfg.ppo.num_envs,
        "updates": updates,
        "sim_steps_per_s": updates * cfg.ppo.batch_size * trainer.bilevel.substeps / best_s,
        "compile_s": compile_s,
        # How often the auto-reset runs: episodes ended per high-level step, and the share of high-level
        # steps on which some env's episode ended.
        "dones_per_hl_step": float(dones.sum()) / hl_steps,
        "hl_steps_with_a_done": float(steps_with_a_done.sum()) / hl_steps,
    }
    return figures, compiled


def _constraint_rows(data) -> int:
    """The constraint Jacobian's rows of an MJX Data: in its `_impl` from MJX 3.17 on (`Data.efc_J` is a
    deprecated passthrough there, and may go), on the Data itself before."""
    impl = getattr(data, "_impl", None)
    return (impl if hasattr(impl, "efc_J") else data).efc_J.shape[-2]


def ab_trainer(plain: Trainer, cfg: TrainConfig, **bilevel_options) -> Trainer:
    """The Trainer of an A/B variant: `cfg`, with these BiLevelEnv fields (a field of the Trainer, so that it
    is not equal to the plain one and is not handed the plain one's compiled phases), on the plain Trainer's
    env and controller objects, so that the env's physics is not traced again for it."""
    from evoctl.train import Trainer

    variant = Trainer(cfg, bilevel_options=tuple(sorted(bilevel_options.items())))
    variant.__dict__["bilevel"] = dataclasses.replace(plain.bilevel, **bilevel_options)  # its cached_property
    return variant


def ppo_phase(trainer, state, updates: int, repeats: int) -> dict:
    cfg = trainer.cfg
    # placed as the trainer places it: a chunk hands its state back in that layout (PPO.state_layout)
    ppo_state = sharding.place_ppo_state(state.ppo, trainer.mesh)
    (ppo_state, _), first_s = _timed(trainer.ppo.train_chunk, ppo_state, updates)
    times = []
    for _ in range(repeats):
        (ppo_state, _), dt = _timed(trainer.ppo.train_chunk, ppo_state, updates)
        times.append(dt)
    sim_steps = updates * cfg.ppo.batch_size * trainer.bilevel.substeps
    rate = sim_steps / min(times)
    return {
        "batch": cfg.ppo.num_envs,
        "updates": updates,
        "sim_steps_per_s": rate,
        "compile_s": max(first_s - sim_steps / rate, 0.0),
    }


def profile_ppo_rollouts(trainer, compiled, state, updates: int, trace_dir: Path, top: int = 30) -> list[str]:
    """One call of `compiled` (ppo_rollouts') under the JAX profiler (a Perfetto trace in trace_dir) ->
    Markdown lines: the device's busy share of the traced span, and its `top` ops by total time, per
    high-level step."""
    jax.block_until_ready(compiled(state.ppo))
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        jax.block_until_ready(compiled(state.ppo))
    traces = sorted(trace_dir.rglob("perfetto_trace.json.gz"))
    if not traces:
        return [f"no Perfetto trace under {trace_dir}"]
    events = json.loads(gzip.decompress(traces[-1].read_bytes()))["traceEvents"]
    names = {
        e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e["name"] == "process_name"
    }
    device = [pid for pid, name in names.items() if "GPU" in name or "TPU" in name]
    # A CPU run has no device lines: every process's events count, host annotations around the XLA ops
    # included, so there "busy" is ~100% and the shares overlap.
    where = set(device) or set(names)
    threads = {
        (e["pid"], e["tid"]): e["args"]["name"]
        for e in events
        if e.get("ph") == "M" and e["name"] == "thread_name" and e["pid"] in where
    }
    # A GPU's kernels are on its "Stream #..." lines; its "XLA Modules" and "XLA Ops" lines span them.
    streams = {key for key, name in threads.items() if name.startswith("Stream")}
    ops = [
        e
        for e in events
        if e.get("ph") == "X"
        and e["pid"] in where
        and (not streams or (e["pid"], e["tid"]) in streams)
        and e.get("dur", 0) > 0
    ]
    if not ops:
        return ["the trace holds no timed ops"]
    span = max(e["ts"] + e["dur"] for e in ops) - min(e["ts"] for e in ops)
    busy, end = 0.0, float("-inf")  # the union of the ops' intervals
    for e in sorted(ops, key=lambda e: e["ts"]):
        start, stop = max(e["ts"], end), e["ts"] + e["dur"]
        busy, end = busy + max(stop - start, 0.0), max(end, stop)
    totals: dict[str, list[float]] = {}
    for e in ops:
        total = totals.setdefault(e["name"], [0, 0.0])
        total[0] += 1
        total[1] += e["dur"]
    hl_steps = updates * trainer.cfg.ppo.num_steps
    lines = [
        f"PPO rollouts under the profiler ({', '.join(names[p] for p in sorted(where))}): "
        f"{len(ops)} ops over {span / 1e3:.1f} ms, busy {busy / span:.1%} of it; {hl_steps} high-level steps "
        f"(x {trainer.bilevel.substeps} simulator steps)",
        "",
        "| op | calls per high-level step | µs per call | share of busy time |",
        "|---|---:|---:|---:|",
    ]
    for name, (count, dur) in sorted(totals.items(), key=lambda kv: -kv[1][1])[:top]:
        label = name if len(name) <= 60 else name[:57] + "..."
        lines.append(f"| `{label}` | {count / hl_steps:.1f} | {dur / count:.1f} | {dur / busy:.1%} |")
    return lines


def peak_memory_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def write_outputs(result: dict, args: argparse.Namespace) -> list[str]:
    """<out>.json and the table <out>.md of what is measured so far (written again as each variant is
    timed, so a run cut short by a time limit keeps what it had); returns the table's lines."""
    result["peak_memory_bytes"] = peak_memory_bytes()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json(out.with_suffix(".json"), result)
    rows = [
        ("raw physics", result["raw_pgpe_batch"]),
        ("PGPE phase", result["pgpe_phase"]),
        ("raw physics", result["raw_ppo_batch"]),
        ("PPO rollouts alone", result["ppo_rollouts"]),
        ("PPO phase", result["ppo_phase"]),
    ]
    for variant, timed in result["ppo_variants"].items():
        rows += [
            (f"PGPE phase, {variant}", timed["pgpe_phase"]),
            (f"PPO rollouts alone, {variant}", timed["ppo_rollouts"]),
            (f"PPO phase, {variant}", timed["ppo_phase"]),
        ]
    lines = [
        f"{result['device_kind']} ({result['device']}), jax {result['jax']}, "
        f"env {args.env}, lowlevel {args.lowlevel}",
        "",
        "| what | batch | sim steps/s | compile s |",
        "|---|---|---|---|",
    ]
    for what, row in rows:
        if row:
            lines.append(
                f"| {what} | {row['batch']} | {row['sim_steps_per_s'] / 1e6:.3f} M | {row['compile_s']:.1f} |"
            )
    lines.append("")
    for phase in ("pgpe", "ppo"):
        if f"{phase}_ratio" in result:
            lines.append(f"{phase.upper()} / raw: {result[f'{phase}_ratio']:.1%}")
    solver = result["solver"]
    if solver["iterations"] > 1 and solver["constraint_rows"] and not args.no_raw:
        lines.append(
            f"(this env's MJX solver iterates up to {solver['iterations']} times a step until it "
            "converges, so a step costs more where more constraints are active: the raw rate, under random "
            "actions, visits other states than the phases' policies, and a ratio is no bound; "
            "docs/performance.md)"
        )
    lines.append(f"PPO phase time in its rollouts: {result['ppo_rollout_share']:.1%} (the rest: GAE, SGD)")
    done_rates = result["ppo_rollouts"]
    lines.append(
        f"PPO rollouts: {done_rates['dones_per_hl_step']:.1f} episodes end per high-level step; some env's "
        f"ends on {done_rates['hl_steps_with_a_done']:.0%} of them"
    )
    for variant, timed in result["ppo_variants"].items():
        if result["raw_pgpe_batch"] and timed["pgpe_phase"]:
            ratio = timed["pgpe_phase"]["sim_steps_per_s"] / result["raw_pgpe_batch"]["sim_steps_per_s"]
            lines.append(f"PGPE / raw with {variant}: {ratio:.1%}")
        if result["raw_ppo_batch"]:
            ratio = timed["ppo_phase"]["sim_steps_per_s"] / result["raw_ppo_batch"]["sim_steps_per_s"]
            lines.append(f"PPO / raw with {variant}: {ratio:.1%}")
    if result["peak_memory_bytes"]:
        lines.append(f"peak device memory: {result['peak_memory_bytes'] / 2**30:.2f} GiB")
    checkpoint.write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default=None, help="default: ant (reacher1d with --smoke)")
    parser.add_argument("--lowlevel", default="mlp")
    parser.add_argument("--pop-size", type=int, default=512)
    parser.add_argument("--rollouts", type=int, default=16)
    parser.add_argument("--generations", type=int, default=1)
    parser.add_argument("--ppo-envs", type=int, default=1024)
    parser.add_argument("--ppo-updates", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument(
        "--cache-dir", default=None, help="persistent XLA compilation cache (warm-compile runs)"
    )
    parser.add_argument(
        "--no-raw",
        action="store_true",
        help="skip the raw physics (an A/B of evoctl's phases on one machine)",
    )
    parser.add_argument(
        "--ppo-variant",
        action="append",
        default=[],
        metavar="KEY=VALUE[,KEY=VALUE]",  # scalar values: a list's commas would split it
        help="also time the PPO phase with these ppo.* values (repeatable), e.g. start_pool=false or "
        "lean_carry=false,substep_unroll=4: an A/B in one process",
    )
    parser.add_argument(
        "--substep-unroll",
        type=int,
        action="append",
        default=[],
        metavar="N",
        help="also time the PGPE and PPO phases with the high-level step's substep scan unrolled N steps "
        "(repeatable; training unrolls only the PPO phase's: ppo.substep_unroll)",
    )
    parser.add_argument(
        "--lean-carry",
        action="store_true",
        help="also time the PGPE phase with BiLevelEnv.lean_carry (only the MJX leaves a step reads carried "
        "through the substep scan), and the PPO phase with it (ppo.lean_carry, on by default)",
    )
    parser.add_argument("--no-pgpe", action="store_true", help="skip the PGPE phase")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also trace one call of the PPO rollouts: <out>_trace/ (Perfetto) and <out>_profile.md",
    )
    parser.add_argument("--smoke", action="store_true", help="tiny CPU run: reacher1d, batch 32, 2 updates")
    parser.add_argument("--out", default="bench", help="output prefix: <out>.json and <out>.md")
    args = parser.parse_args()
    if args.smoke:  # the sizes only: --env is kept where given
        args.pop_size, args.rollouts, args.ppo_envs, args.ppo_updates = 8, 4, 32, 2
        args.repeats = 1
    args.env = args.env or ("reacher1d" if args.smoke else "ant")
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

    from evoctl.algos.pgpe import PGPEConfig
    from evoctl.algos.ppo import PPOConfig
    from evoctl.config import BudgetConfig, EnvConfig, LowLevelConfig, TrainConfig
    from evoctl.train import Trainer, environment_info

    cfg = TrainConfig(
        env=EnvConfig(name=args.env),
        lowlevel=LowLevelConfig(name=args.lowlevel),
        ppo=PPOConfig(num_envs=args.ppo_envs, num_minibatches=8 if args.ppo_envs >= 64 else 2),
        pgpe=PGPEConfig(pop_size=args.pop_size, rollouts=args.rollouts, generations=args.generations),
        budget=BudgetConfig(name="bench"),
    )
    trainer = Trainer(cfg)
    env = trainer.bilevel.env
    state = trainer.init(jax.random.PRNGKey(0))
    episode = env.episode_sim_steps
    pgpe_batch = args.pop_size * args.rollouts
    ppo_steps = cfg.ppo.num_steps * trainer.bilevel.substeps
    opt = env.unwrapped.sys.opt
    result = {
        # where the solver iterates to convergence, a step's cost depends on the constraints active in the
        # states visited: the raw rate's (random actions) and the phases' (their policies') differ
        "solver": {
            "iterations": int(opt.iterations),
            "ls_iterations": int(opt.ls_iterations),
            "constraint_rows": _constraint_rows(state.ppo.env_state.sim.pipeline_state),
        },
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "environment": environment_info(),
        "env": args.env,
        "lowlevel": args.lowlevel,
        "config": dataclasses.asdict(cfg),
        "raw_pgpe_batch": None if args.no_raw else raw_physics(env, pgpe_batch, episode, args.repeats),
        "raw_ppo_batch": None if args.no_raw else raw_physics(env, cfg.ppo.num_envs, ppo_steps, args.repeats),
        "pgpe_phase": pgpe_phase(trainer, state, args.repeats)
        if trainer.trainable and not args.no_pgpe
        else None,
    }
    # Before ppo_phase: train_chunk donates state.ppo.
    result["ppo_rollouts"], rollouts = ppo_rollouts(trainer, state, args.ppo_updates, args.repeats)
    result["ppo_phase"] = ppo_phase(trainer, state, args.ppo_updates, args.repeats)
    # The share of the PPO phase's time that its rollouts take (the rest: GAE, SGD, normalizer).
    result["ppo_rollout_share"] = (
        result["ppo_phase"]["sim_steps_per_s"] / result["ppo_rollouts"]["sim_steps_per_s"]
    )
    for phase, raw in (("pgpe", "raw_pgpe_batch"), ("ppo", "raw_ppo_batch")):
        if result[f"{phase}_phase"] and result[raw]:
            result[f"{phase}_ratio"] = (
                result[f"{phase}_phase"]["sim_steps_per_s"] / result[raw]["sim_steps_per_s"]
            )
    result["ppo_variants"] = {}
    lines = write_outputs(result, args)
    variants = []  # (name, trainer, whether its PGPE phase differs from the plain one's)
    for variant in args.ppo_variant:
        overrides = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in variant.split(","))}
        ppo_cfg = dataclasses.replace(cfg.ppo, **overrides)
        variants.append((variant, ab_trainer(trainer, dataclasses.replace(cfg, ppo=ppo_cfg)), False))
    for unroll in args.substep_unroll:  # the same config, the bi-level step of both phases unrolled
        # the PPO phase's through its config (ppo.substep_unroll), the PGPE phase's (which training keeps
        # at 1) through the Trainer's bi-level step
        ppo_cfg = dataclasses.replace(cfg.ppo, substep_unroll=unroll)
        variants.append(
            (
                f"unroll={unroll}",
                ab_trainer(trainer, dataclasses.replace(cfg, ppo=ppo_cfg), unroll=unroll),
                True,
            )
        )
    if args.lean_carry:  # both phases' bi-level step (the PPO phase's keeps the config's unroll)
        variants.append(("lean_carry", ab_trainer(trainer, cfg, lean_carry=True), True))
    for variant, variant_trainer, changes_pgpe in variants:
        variant_state = variant_trainer.init(jax.random.PRNGKey(0))
        result["ppo_variants"][variant] = {
            "pgpe_phase": pgpe_phase(variant_trainer, variant_state, args.repeats)
            if changes_pgpe and variant_trainer.trainable and not args.no_pgpe
            else None,
            "ppo_rollouts": ppo_rollouts(variant_trainer, variant_state, args.ppo_updates, args.repeats)[0],
            "ppo_phase": ppo_phase(variant_trainer, variant_state, args.ppo_updates, args.repeats),
        }
        lines = write_outputs(result, args)
    print("\n".join(lines))
    if args.profile:  # after the table is on disk: a profiler that fails on some machine costs only itself
        trace = Path(f"{args.out}_trace")
        try:
            fresh = trainer.init(jax.random.PRNGKey(0))  # state.ppo went to ppo_phase (donated)
            profile = profile_ppo_rollouts(trainer, rollouts, fresh, args.ppo_updates, trace)
        except Exception as error:  # reported in the profile's file; the bench's results stand
            profile = [f"the profile failed: {type(error).__name__}: {error}"]
        Path(f"{args.out}_profile.md").write_text("\n".join(profile) + "\n")
        print("\n".join(profile))


if __name__ == "__main__":
    main()
