"""The 500 Hz environment suite: contracts, timing, physics against MuJoCo's C engine, PD gains, rewards."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.io import mjcf

from evoctl.catalog import BRAX_TASK_NAMES, ENV_OPTIONS, OBSERVATION_SIZES
from evoctl.envs import EPISODE_SIM_STEPS, REGISTRY, SIM_DT, env_names, make_env
from evoctl.envs.brax_tasks import BRAX_TASKS
from evoctl.envs.reacher1d import ASSETS

NUM_ENVS, NUM_STEPS = 2, 8


def test_registry_has_the_14_envs():
    assert set(env_names()) == {
        "ant", "halfcheetah", "hopper", "humanoid", "humanoidstandup", "inverted_pendulum",
        "inverted_double_pendulum", "pusher", "reacher", "swimmer", "walker2d",
        "reacher1d", "safety_reacher", "safety_halfcheetah",
    }  # fmt: skip
    # what env= and its options are checked against before JAX loads: the names the registry builds
    assert set(REGISTRY) == set(ENV_OPTIONS) == set(OBSERVATION_SIZES)
    assert set(BRAX_TASKS) == set(BRAX_TASK_NAMES)


_ROLLOUTS = {}


def short_rollout(name):
    """Per env, once: vmapped reset + a lax.scan of NUM_STEPS random actions, all in one jit. Compiled with
    XLA's backend optimisation off where that is faster: what is checked is the program, not its speed, and
    the physics compile in about half the time (this CPU: hopper 18.1 -> 10.3 s, humanoidstandup 22.7 ->
    13.7 s). Not pusher's: its 8 steps then run for 138 s instead of 0.26 s."""
    if name not in _ROLLOUTS:
        env = make_env(name)
        options = {} if name == "pusher" else {"xla_backend_optimization_level": 0}

        @functools.partial(jax.jit, compiler_options=options)
        def run(key):
            key_reset, key_actions = jax.random.split(key)
            state = jax.vmap(env.reset)(jax.random.split(key_reset, NUM_ENVS))

            def body(state, key_step):
                action = jax.random.uniform(key_step, (NUM_ENVS, env.action_size), minval=-1, maxval=1)
                state = jax.vmap(env.step)(state, action)
                pipeline = state.pipeline_state
                return state, (
                    state.obs,
                    state.reward,
                    state.done,
                    pipeline.time,
                    state.metrics,
                    action,
                    pipeline.ctrl,
                )

            return jax.lax.scan(body, state, jax.random.split(key_actions, NUM_STEPS))

        _ROLLOUTS[name] = (env, run(jax.random.PRNGKey(0)))
    return _ROLLOUTS[name]


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_env_runs_in_jit_vmap_scan(name):
    env, (_, (obs, reward, done, time, *_)) = short_rollout(name)
    assert env.sim_dt == pytest.approx(SIM_DT)
    assert obs.shape == (NUM_STEPS, NUM_ENVS, env.observation_size)
    assert env.observation_size == OBSERVATION_SIZES[name]  # the size `evoctl envs` lists
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(reward)).all()
    expected_time = SIM_DT * np.arange(1, NUM_STEPS + 1)[:, None]
    np.testing.assert_allclose(np.asarray(time), np.broadcast_to(expected_time, time.shape), rtol=1e-5)
    kp, kd = env.pd_gains()
    assert kp.shape == kd.shape == (env.action_size,)
    assert (kd > 0).all() and np.isfinite(kd).all()


@pytest.mark.parametrize(
    "name, reward_of",
    [
        ("reacher", lambda m: m["reward_dist"]),
        ("pusher", lambda m: m["reward_dist"] + 0.5 * m["reward_near"]),
        ("humanoidstandup", lambda m: m["reward_linup"] + 1.0),
    ],
)
def test_hard_coded_control_cost_is_removed(name, reward_of):
    _, (_, (_, reward, _, _, metrics, *_)) = short_rollout(name)
    ctrl_key = "reward_quadctrl" if "reward_quadctrl" in metrics else "reward_ctrl"
    assert np.abs(np.asarray(metrics[ctrl_key])).min() > 1e-4  # the task did charge for the random actions
    np.testing.assert_allclose(np.asarray(reward), np.asarray(reward_of(metrics)), rtol=1e-6, atol=1e-6)


def test_ant_has_no_control_cost():
    _, (_, (_, reward, _, _, metrics, *_)) = short_rollout("ant")
    assert np.all(np.asarray(metrics["reward_ctrl"]) == 0.0)
    expected = metrics["reward_forward"] + metrics["reward_survive"] + metrics["reward_contact"]
    np.testing.assert_allclose(np.asarray(reward), np.asarray(expected), rtol=1e-6, atol=1e-6)


def _episode(env, action_value, steps=EPISODE_SIM_STEPS + 5):
    @jax.jit
    def run(key):
        state = env.reset(key)

        def body(state, _):
            state = env.step(state, jnp.full(env.action_size, action_value))
            return state, (state.done, state.info["truncation"], state.info["steps"])

        return jax.lax.scan(body, state, length=steps)[1]

    return jax.tree.map(np.asarray, run(jax.random.PRNGKey(3)))


def test_episode_ends_exactly_at_1000_simulator_steps():
    done, truncation, steps = _episode(make_env("reacher1d"), 0.3)
    first_done = int(np.argmax(done > 0))
    assert first_done == EPISODE_SIM_STEPS - 1 and steps[first_done] == EPISODE_SIM_STEPS
    assert truncation[first_done] == 1.0 and done[:first_done].sum() == 0


def test_task_termination_ends_the_episode_early_without_truncation():
    done, truncation, _ = _episode(make_env("inverted_pendulum"), 1.0)
    first_done = int(np.argmax(done > 0))
    assert 0 < first_done < EPISODE_SIM_STEPS - 1
    assert truncation[first_done] == 0.0


def _compare_with_c(env, steps=100, seed=0):
    """Steps MJX (float32) and MuJoCo's C mj_step (float64) from the same state with the same controls."""
    model = env.mj_model
    opt = env.unwrapped.sys.opt
    model.opt.timestep, model.opt.iterations, model.opt.ls_iterations = (
        SIM_DT,
        int(opt.iterations),
        int(opt.ls_iterations),
    )
    model.opt.solver, model.opt.disableflags = int(opt.solver), int(opt.disableflags)
    state = jax.jit(env.reset)(jax.random.PRNGKey(seed))
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = np.asarray(state.pipeline_state.q), np.asarray(state.pipeline_state.qd)
    ctrls = np.random.default_rng(seed).uniform(0.4, 1.0, (steps, env.action_size))  # keeps the arm moving
    step = jax.jit(env.step)
    qpos_c, qpos_mjx = [], []
    for ctrl in ctrls:
        state = step(state, jnp.asarray(ctrl, jnp.float32))
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        qpos_c.append(data.qpos.copy())
        qpos_mjx.append(np.asarray(state.pipeline_state.q))
    return np.array(qpos_c), np.array(qpos_mjx)


@pytest.mark.parametrize("name", ["reacher1d", "reacher"])
def test_mjx_matches_mujoco_c_for_100_steps(name):
    qpos_c, qpos_mjx = _compare_with_c(make_env(name))
    assert np.abs(qpos_c[-1] - qpos_c[0]).max() > 0.05  # the arm moved
    # float32 MJX against float64 C after 100 steps; measured 2026-12-14: reacher1d 2e-8 rad, reacher 6e-7 rad
    np.testing.assert_allclose(qpos_mjx, qpos_c, atol=1e-5)


def _mujoco_kv_for_dampratio(spec: mujoco.MjSpec, gears: np.ndarray, kp: float) -> np.ndarray:
    """Replaces every motor by <position kp="g*Kp" dampratio="1"> with gear 1 and returns the compiled kv."""
    for actuator, gear in zip(list(spec.actuators), gears, strict=True):
        actuator.gear[0] = 1.0
        actuator.set_to_position(kp=float(gear * kp), dampratio=1.0)
    model = spec.compile()
    return -model.actuator_biasprm[:, 2]


@pytest.mark.parametrize(
    "name, spec_of",
    [
        ("reacher1d", lambda: mujoco.MjSpec.from_file(str(ASSETS / "reacher1d.xml"))),
        (
            "ant",
            lambda: mujoco.MjSpec.from_file(str(mjcf.epath.resource_path("brax") / "envs/assets/ant.xml")),
        ),
        (
            "hopper",
            lambda: mujoco.MjSpec.from_file(str(mjcf.epath.resource_path("brax") / "envs/assets/hopper.xml")),
        ),
        (
            "inverted_pendulum",
            lambda: mujoco.MjSpec.from_file(
                str(mjcf.epath.resource_path("brax") / "envs/assets/inverted_pendulum.xml")
            ),
        ),
    ],
)
def test_kd_matches_mujoco_dampratio(name, spec_of):
    env = make_env(name)
    kp, kd = env.pd_gains()
    kv = _mujoco_kv_for_dampratio(spec_of(), env.joints.torque_scale, kp=1.0)
    np.testing.assert_allclose(env.joints.torque_scale * kd, kv, rtol=1e-6)


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_torque_scale_is_the_torque_per_unit_of_action(name):
    """What the task's own step makes of an action: ctrl * gear = torque_scale * action (every range here is
    symmetric). Brax's humanoids, inverted_pendulum and pusher rescale the action onto their ctrl range
    (±0.4, ±3, ±2); left out of the gains, the humanoids' PD would be damped at 0.63 of critical, the pendulum
    at 1.7 times."""
    env, (_, (*_, action, ctrl)) = short_rollout(name)
    np.testing.assert_allclose(ctrl * env.joints.gear, action * env.joints.torque_scale, rtol=1e-5, atol=1e-6)


def test_kd_uses_inverse_inertia_diagonal_not_mass_diagonal():
    env = make_env("hopper")
    data = mujoco.MjData(env.mj_model)
    mujoco.mj_forward(env.mj_model, data)
    mass = np.zeros((env.mj_model.nv,) * 2)
    mujoco.mj_fullM(env.mj_model, data, mass)
    diag = mass[env.joints.qvel_adr, env.joints.qvel_adr]
    assert (diag > env.joints.reflected_inertia * 1.5).any()  # coupled joints: M_jj overstates the inertia


def test_safety_reacher_obstacle_frequency_over_2000_resets():
    env = make_env("safety_reacher")
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(7), 2000))
    fraction = float(states.info["obstacle"].mean())
    assert 0.22 <= fraction <= 0.28
    assert env.observation_size == 8 and np.all(np.asarray(states.obs[:, -1]) == 0.0)


def test_safety_reacher_penalises_and_counts_forces_above_threshold():
    threshold, penalty = 0.05, 2.0
    env = make_env("safety_reacher", obstacle_prob=1.0, force_threshold=threshold, violation_penalty=penalty)

    @jax.jit
    def run(key):
        state = env.reset(key)

        def body(state, i):
            # push into the obstacle, ease off, push again: forces on both sides of the threshold
            action = jnp.where((i // 50) % 2 == 0, 1.0, 0.05) * jnp.ones(1)
            state = env.step(state, action)
            return state, (state.obs, state.reward, state.metrics)

        return jax.lax.scan(body, state, jnp.arange(400))[1]

    obs, reward, metrics = jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))
    force = metrics["contact_force"]
    above, touching_below = force > threshold, (force > 0) & (force <= threshold)
    assert above.sum() > 5 and touching_below.sum() > 0
    np.testing.assert_array_equal(obs[:, -1], force)  # the sensor is in the observation
    np.testing.assert_allclose(reward, -metrics["distance"] - penalty * above, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(metrics["violations"], np.cumsum(above))


def test_safety_halfcheetah_has_halfcheetah_dynamics(tmp_path, monkeypatch, capfd, recwarn, caplog):
    monkeypatch.chdir(tmp_path)
    cheetah, safety = make_env("halfcheetah"), make_env("safety_halfcheetah")
    # Brax's half_cheetah.xml sets the deprecated settotalmass: MuJoCo's warning about it (C and Python) is
    # dropped, and no MUJOCO_LOG.TXT is left in the working directory
    assert "settotalmass" not in "".join(capfd.readouterr()) + caplog.text  # MuJoCo's C prints to stdout
    assert not [w for w in recwarn if "settotalmass" in str(w.message)], [str(w.message) for w in recwarn]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    np.testing.assert_allclose(safety.joints.reflected_inertia, cheetah.joints.reflected_inertia, rtol=1e-9)
    np.testing.assert_allclose(safety.mj_model.body_mass[:-1], cheetah.mj_model.body_mass, rtol=1e-9)
    # MJX's collision pairs: halfcheetah's, and the hurdle with the cheetah's geoms only. A pair of the
    # hurdle and the floor (MJX keeps a mocap body's pair with the world) put the parked hurdle, 10 m inside
    # the floor's half-space, into every step's solver and changed the cheetah's motion.
    from mujoco.mjx._src.collision_driver import geom_pairs

    name = lambda model, g: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    pairs = lambda model: {frozenset((name(model, a), name(model, b))) for a, b, _ in geom_pairs(model)}
    added = pairs(safety.mj_model) - pairs(cheetah.mj_model)
    assert added and all("obstacle" in pair and "floor" not in pair for pair in added), added


def test_safety_halfcheetah_hurdle_collides():
    env = make_env("safety_halfcheetah", obstacle_prob=1.0, force_threshold=0.0)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    # move the hurdle onto the cheetah's head (its torso's capsule collides with nothing, as in Brax): the
    # sensor must read the contact (the cheetah's, not the floor's: the hurdle has no pair with the floor)
    head = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "head")
    pipeline = state.pipeline_state.replace(mocap_pos=state.pipeline_state.geom_xpos[head][None])
    state = state.replace(pipeline_state=pipeline)
    step = jax.jit(env.step)
    forces = []
    for _ in range(20):
        state = step(state, jnp.zeros(env.action_size))
        forces.append(float(state.metrics["contact_force"]))
    assert max(forces) > 0.0 and float(state.metrics["violations"]) > 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"name": "antt"}, "registered envs: ant"),
        ({"name": "safety_reacher", "obstacle_prob": 1.5}, "obstacle_prob must be in [0, 1]"),
        ({"name": "safety_reacher", "force_threshold": -1.0}, "force_threshold must be >= 0"),
        ({"name": "ant", "obstacle_prob": 0.5}, "its options are: episode_sim_steps"),
        ({"name": "reacher1d", "kp": 0.0}, "env.kp must be > 0"),
    ],
)
def test_bad_input_fails_with_a_clear_message(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        make_env(**kwargs)
