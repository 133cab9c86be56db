"""Low-level controllers: the PD law and target mappings against closed forms, torque holding, exact PD/MLP
mixing per variant, the registry, and every controller stepping reacher1d inside one jitted scan."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from evoctl.catalog import LOWLEVEL_NAMES, LOWLEVEL_OPTIONS, TRAINABLE_LOWLEVELS  # noqa: E402
from evoctl.config import EnvConfig, LowLevelConfig, TrainConfig  # noqa: E402
from evoctl.controllers import (  # noqa: E402
    CONTROLLERS,
    ControllerState,
    JointFacts,
    JointReading,
    build_controller,
    compute_pd_torque,
    controller_names,
    controller_options,
    make_controller,
)
from evoctl.envs import SIM_DT, SUBSTEPS, make_env  # noqa: E402

PI = float(np.pi)
# Two joints: an unlimited hinge (±pi by convention) and a limited one on [-1, 2].
JOINTS = JointFacts.create(
    kp=[1.0, 2.0], kd=[0.5, 0.2], range_low=[-PI, -1.0], range_high=[PI, 2.0], limited=[False, True]
)
OBS_SIZE = 5
MLP_VARIANTS = ["mlp", "mlp_joint", "mlp_error", "mlp_target"]


def reading(q, qd, obs=None) -> JointReading:
    obs = jnp.arange(OBS_SIZE, dtype=jnp.float32) / OBS_SIZE if obs is None else obs
    return JointReading(obs=obs, q=jnp.asarray(q, jnp.float32), qd=jnp.asarray(qd, jnp.float32))


@pytest.fixture(scope="module")
def env():
    return make_env("reacher1d")


def test_registry_holds_the_ten_controllers_of_the_spec():
    assert controller_names() == [
        "pd",
        "pd_delta",
        "pd_velocity",
        "pd_kp",
        "torque",
        "torque_500hz",
        "mlp",
        "mlp_joint",
        "mlp_error",
        "mlp_target",
    ]
    assert tuple(controller_names()) == LOWLEVEL_NAMES  # what lowlevel= is checked against, before JAX
    for name in CONTROLLERS:
        controller = build_controller(name, JOINTS, OBS_SIZE)
        assert controller.name == name
        assert controller == build_controller(name, JOINTS, OBS_SIZE)
        assert hash(controller) == hash(build_controller(name, JOINTS, OBS_SIZE))  # a safe jit static
        assert controller.trainable == name.startswith("mlp") == (name in TRAINABLE_LOWLEVELS)
        assert controller.hl_action_size == (4 if name == "pd_kp" else 2)
        assert controller.substeps == (1 if name == "torque_500hz" else SUBSTEPS)
        params = controller.init(jax.random.key(0))
        assert (params == {}) != controller.trainable


def test_the_config_offers_each_controller_its_own_options_but_the_timing():
    """What `lowlevel.<option>=` may set (checked before JAX loads) is what each class takes, less the
    fields the bi-level timing fixes."""
    timing = {"substeps", "sim_dt"}
    for name in CONTROLLERS:
        assert LOWLEVEL_OPTIONS[name] == tuple(o for o in controller_options(name) if o not in timing), name


@pytest.mark.parametrize(
    "name, options, check",
    [
        ("mlp", {"hidden_sizes": [16, 8], "out_init_scale": 0.5}, lambda c: c.hidden_sizes == (16, 8)),
        ("pd_delta", {"max_delta": 0.1}, lambda c: c.max_delta == (0.1,)),
        ("pd_velocity", {"max_velocity": 3.0}, lambda c: c.max_velocity == (3.0,)),
        ("pd_kp", {"kp_scale_min": 0.5, "kp_scale_max": 4.0}, lambda c: c.kp_scale_max == 4.0),
    ],
)
def test_lowlevel_options_of_the_config_reach_the_controller(name, options, check):
    from evoctl.train import Trainer

    cfg = TrainConfig(env=EnvConfig(name="reacher1d"), lowlevel=LowLevelConfig(name=name, **options))
    controller = Trainer(cfg).bilevel.controller
    assert check(controller), controller
    if name == "mlp":  # reacher1d: 1 joint; the first layer takes [hl action, obs]
        params = controller.init(jax.random.key(0))
        kernels = [leaf.shape for leaf in jax.tree.leaves(params) if leaf.ndim == 2]
        assert [k[1] for k in kernels] == [16, 8, 1]


@pytest.mark.parametrize(
    "name, options, message",
    [
        (
            "pd",
            {"max_delta": 0.1},
            "lowlevel=pd has no such option (it has none); max_delta is an option of pd_delta",
        ),
        (
            "pd_kp",
            {"hidden_sizes": (8,)},
            "its options: kp_scale_min, kp_scale_max); hidden_sizes is an option of mlp,",
        ),
        ("mlp", {"hidden_sizes": ()}, "lowlevel.hidden_sizes=[]: must be one or more positive ints"),
        ("mlp", {"hidden_sizes": (8, 0)}, "lowlevel.hidden_sizes=[8, 0]: must be one or more positive ints"),
        ("mlp", {"out_init_scale": -1.0}, "lowlevel.out_init_scale=-1.0: must be a number >= 0"),
        ("pd_delta", {"max_delta": 0.0}, "lowlevel.max_delta=0.0: must be a number > 0"),
        ("pd_kp", {"kp_scale_min": 1.0}, "lowlevel.kp_scale_min=1.0: must be a number in (0, 1)"),
        ("pd_kp", {"kp_scale_max": 0.5}, "lowlevel.kp_scale_max=0.5: must be a number > 1"),
        ("pd_delta", {"max_delta": (0.1, 0.2)}, "lowlevel.max_delta=(0.1, 0.2): must be a number > 0"),
    ],
)
def test_a_lowlevel_option_out_of_place_or_range_is_refused_by_the_config(name, options, message):
    with pytest.raises(ValueError) as info:
        LowLevelConfig(name=name, **options)
    assert message in str(info.value)


def test_unknown_name_and_option_list_the_valid_ones(env):
    with pytest.raises(ValueError, match="valid names") as info:
        make_controller("pid", env)
    for name in CONTROLLERS:
        assert name in str(info.value)
    with pytest.raises(ValueError, match="max_delta"):
        build_controller("pd_delta", JOINTS, OBS_SIZE, max_dleta=0.1)
    with pytest.raises(ValueError, match="kp_scale_min"):
        build_controller("pd_kp", JOINTS, OBS_SIZE, kp_scale_min=1.5)


def test_pd_torque_matches_its_closed_form_and_clips():
    kp, kd = np.array([1.0, 2.0, 1.0, 0.5]), np.array([0.5, 0.2, 0.1, 0.3])
    q_target, q, qd = (
        np.array([0.3, 1.0, -2.0, 0.0]),
        np.array([0.1, 0.0, 0.0, 0.4]),
        np.array([0.2, 1.0, 0, -1]),
    )
    # 1*0.2 - 0.5*0.2 = 0.1; 2*1 - 0.2 = 1.8 -> 1; -2 -> -1; 0.5*(-0.4) + 0.3 = 0.1
    u = compute_pd_torque(kp, kd, q_target, q, qd)
    np.testing.assert_allclose(u, [0.1, 1.0, -1.0, 0.1], rtol=1e-6)


def test_pd_maps_the_action_onto_the_joint_range(env):
    pd = build_controller("pd", JOINTS, OBS_SIZE)
    r = reading([0.5, 0.5], [0.0, 0.0])
    for action, target in [(-1.0, [-PI, -1.0]), (1.0, [PI, 2.0]), (0.0, [0.0, 0.5]), (3.0, [PI, 2.0])]:
        state = pd.begin(jnp.full(2, action), r)
        np.testing.assert_allclose(state.q_target, target, rtol=1e-6, atol=1e-6)
        u, _ = pd.apply({}, state, jnp.full(2, action), r, 1.0)
        np.testing.assert_allclose(
            u, np.clip(np.array([1.0, 2.0]) * (np.array(target) - 0.5), -1, 1), rtol=1e-6
        )
    # reacher1d's shoulder is unlimited: its targets span ±pi
    pd_env = make_controller("pd", env)
    assert not env.joints.limited[0]
    r_env = JointReading(jnp.zeros(env.observation_size), jnp.zeros(1), jnp.zeros(1))
    np.testing.assert_allclose(pd_env.begin(jnp.array([-1.0]), r_env).q_target, [-PI], rtol=1e-6)
    np.testing.assert_allclose(pd_env.begin(jnp.array([1.0]), r_env).q_target, [PI], rtol=1e-6)


def test_torque_is_held_for_every_substep():
    torque = build_controller("torque", JOINTS, OBS_SIZE)
    action = jnp.array([0.3, 1.7])
    readings = reading(
        jnp.linspace(-1, 1, 32).reshape(16, 2),
        jnp.linspace(2, -2, 32).reshape(16, 2),
        jnp.ones((16, OBS_SIZE)),
    )

    def substep(state, r):
        u, state = torque.apply({}, state, action, r, 0.5)
        return state, u

    first = jax.tree.map(lambda x: x[0], readings)
    _, us = jax.lax.scan(substep, torque.begin(action, first), readings)
    np.testing.assert_array_equal(us, np.tile([0.3, 1.0], (16, 1)).astype(np.float32))
    assert build_controller("torque_500hz", JOINTS, OBS_SIZE).substeps == 1


@pytest.mark.parametrize("name", MLP_VARIANTS)
def test_mixing_is_exact_at_alpha_one_zero_and_half(name):
    # out_init_scale=1 so that the MLP term is far from 0 and from the PD term
    controller = build_controller(name, JOINTS, OBS_SIZE, out_init_scale=1.0)
    params = controller.init(jax.random.key(1))
    hl_action, q, qd = jnp.array([0.2, -0.6]), jnp.array([0.4, -0.3]), jnp.array([0.5, -1.5])
    r = reading(q, qd)
    state = controller.begin(hl_action, r)
    q_target = JOINTS.map_to_range(hl_action)
    expected_input = {
        "mlp": jnp.concatenate([hl_action, r.obs]),
        "mlp_joint": jnp.concatenate([hl_action, q, qd]),
        "mlp_error": jnp.concatenate([q_target - q, qd]),
        "mlp_target": hl_action,
    }[name]
    input_size = {"mlp": 2 + OBS_SIZE, "mlp_joint": 6, "mlp_error": 4, "mlp_target": 2}[name]
    assert controller.input_size == input_size == expected_input.shape[0]
    assert params["params"]["Dense_0"]["kernel"].shape == (input_size, 64)

    pd = compute_pd_torque(jnp.array(JOINTS.kp), jnp.array(JOINTS.kd), q_target, q, qd)
    mlp = controller.network.apply(params, expected_input)
    assert np.all(np.abs(np.asarray(mlp - pd)) > 1e-3)
    u1, state1 = controller.apply(params, state, hl_action, r, 1.0)
    u0, _ = controller.apply(params, state, hl_action, r, 0.0)
    u_half, _ = controller.apply(params, state, hl_action, r, 0.5)
    np.testing.assert_array_equal(u1, pd)
    np.testing.assert_array_equal(u0, mlp)
    np.testing.assert_allclose(u_half, 0.5 * (np.asarray(pd) + np.asarray(mlp)), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(state1.q_target, q_target)


def test_mlp_apply_vmaps_over_a_population_of_params():
    controller = build_controller("mlp", JOINTS, OBS_SIZE, out_init_scale=1.0)
    population = jax.vmap(controller.init)(jax.random.split(jax.random.key(2), 4))
    hl_action, r = jnp.array([0.1, 0.9]), reading([0.0, 1.0], [0.3, 0.0])
    state = controller.begin(hl_action, r)
    batched, _ = jax.vmap(controller.apply, in_axes=(0, None, None, None, None))(
        population, state, hl_action, r, 0.3
    )
    assert batched.shape == (4, 2)
    for i in range(4):
        one = jax.tree.map(lambda x, i=i: x[i], population)
        np.testing.assert_allclose(batched[i], controller.apply(one, state, hl_action, r, 0.3)[0], rtol=1e-6)
    assert np.unique(np.asarray(batched[:, 0])).size == 4


def test_pd_delta_targets_the_q_captured_at_begin():
    delta = build_controller("pd_delta", JOINTS, OBS_SIZE)
    np.testing.assert_allclose(delta.max_delta, [0.25 * 2 * PI, 0.75])  # [ours] a quarter of each span
    hl_action = jnp.array([0.5, -1.0])
    state = delta.begin(hl_action, reading([3.0, 0.2], [0.0, 0.0]))
    np.testing.assert_allclose(state.q_target, [3.0 + 0.25 * PI, 0.2 - 0.75], rtol=1e-6)  # unlimited: no clip
    later = reading([2.0, 0.5], [0.1, -0.2])
    u, state_after = delta.apply({}, state, hl_action, later, 1.0)
    expected = np.clip(
        np.array([1.0, 2.0]) * (np.array([3.0 + 0.25 * PI, -0.55]) - [2.0, 0.5]) - [0.05, -0.04], -1, 1
    )
    np.testing.assert_allclose(u, expected, rtol=1e-5)
    np.testing.assert_array_equal(state_after.q_target, state.q_target)
    # the limited joint's target is clipped to its range
    clipped = delta.begin(jnp.array([0.0, 1.0]), reading([0.0, 1.9], [0.0, 0.0]))
    np.testing.assert_allclose(clipped.q_target, [0.0, 2.0])
    custom = build_controller("pd_delta", JOINTS, OBS_SIZE, max_delta=0.1)
    assert custom.max_delta == (0.1, 0.1)


def test_pd_velocity_integrates_the_target_velocity():
    velocity = build_controller("pd_velocity", JOINTS, OBS_SIZE)
    np.testing.assert_allclose(velocity.max_velocity, [2 * PI, 3.0])  # [ours] one span per second
    hl_action = jnp.array([0.5, 1.0])
    state = velocity.begin(hl_action, reading([-0.4, 1.99], [0.0, 0.0]))
    np.testing.assert_allclose(state.q_target, [-0.4, 1.99], rtol=1e-6)
    targets = []
    for k in range(1, 6):
        r = reading([0.1 * k, 1.5], [0.2, -0.1])
        u, state = velocity.apply({}, state, hl_action, r, 1.0)
        targets.append(np.asarray(state.q_target))
        np.testing.assert_allclose(
            u,
            compute_pd_torque(np.array([1.0, 2.0]), np.array([0.5, 0.2]), targets[-1], r.q, r.qd),
            rtol=1e-6,
        )
    k = np.arange(1, 6)
    np.testing.assert_allclose(np.array(targets)[:, 0], -0.4 + k * SIM_DT * PI, rtol=1e-5)
    np.testing.assert_allclose(np.array(targets)[:, 1], np.minimum(1.99 + k * SIM_DT * 3.0, 2.0), rtol=1e-6)
    assert targets[-1][1] == pytest.approx(2.0)  # clipped at the limit from step 2 on


def test_pd_kp_scales_stiffness_and_keeps_critical_damping():
    stiff = build_controller("pd_kp", JOINTS, OBS_SIZE)
    np.testing.assert_allclose(
        stiff.stiffness_scale(jnp.array([-1.0, 0.0, 1.0, -0.5, 5.0])), [0.1, 1.0, 2.0, 0.55, 2.0], rtol=1e-6
    )
    hl_action = jnp.array([0.0, 0.0, -1.0, 1.0])  # targets at mid-range, scales 0.1 and 2
    r = reading([0.2, 0.1], [0.3, 0.4])
    state = stiff.begin(hl_action, r)
    np.testing.assert_allclose(state.q_target, [0.0, 0.5], atol=1e-6)
    u, _ = stiff.apply({}, state, hl_action, r, 1.0)
    expected = [
        0.1 * 1.0 * (0.0 - 0.2) - np.sqrt(0.1) * 0.5 * 0.3,
        2 * 2.0 * (0.5 - 0.1) - np.sqrt(2) * 0.2 * 0.4,
    ]
    np.testing.assert_allclose(u, np.clip(expected, -1, 1), rtol=1e-5)


def test_every_controller_steps_reacher1d_in_one_jitted_scan(env):
    """All controllers side by side in one scan of 16 substeps over a vmapped env batch (one env compile):
    one env each for the fixed controllers, a population of 4 param sets (4 envs) for each mlp variant."""
    controllers = [make_controller(name, env) for name in controller_names()]
    population = 4
    keys = jax.random.split(jax.random.key(3), len(controllers))
    sizes = [population if c.trainable else 1 for c in controllers]
    params = [
        jax.vmap(c.init)(jax.random.split(k, population)) if c.trainable else {}
        for c, k in zip(controllers, keys, strict=True)
    ]
    hl_actions = [jnp.full(c.hl_action_size, 0.5) for c in controllers]
    qpos_adr, qvel_adr = env.joints.qpos_adr, env.joints.qvel_adr
    alpha = jnp.asarray(0.5)

    def read(state) -> JointReading:
        return JointReading(state.obs, state.pipeline_state.q[qpos_adr], state.pipeline_state.qd[qvel_adr])

    def split(batch):
        bounds = np.cumsum([0, *sizes])
        return [
            jax.tree.map(lambda x, lo=lo, hi=hi: x[lo:hi], batch)
            for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)
        ]

    def begin_all(readings, step, ctrl_states):
        new = []
        for c, a, r, cs in zip(controllers, hl_actions, split(readings), ctrl_states, strict=True):
            fresh = jax.vmap(c.begin, in_axes=(None, 0))(a, r)
            new.append(jax.tree.map(lambda f, o, c=c: jnp.where(step % c.substeps == 0, f, o), fresh, cs))
        return new

    @jax.jit
    def rollout(env_states, params):
        def substep(carry, step):
            env_states, ctrl_states = carry
            readings = jax.vmap(read)(env_states)
            ctrl_states = begin_all(readings, step, ctrl_states)
            torques, next_states = [], []
            for c, p, a, r, cs in zip(
                controllers, params, hl_actions, split(readings), ctrl_states, strict=True
            ):
                apply = jax.vmap(c.apply, in_axes=(0 if c.trainable else None, 0, None, 0, None))
                u, cs = apply(p, cs, a, r, alpha)
                torques.append(u)
                next_states.append(cs)
            torque = jnp.concatenate(torques)
            env_states = jax.vmap(env.step)(env_states, torque)
            return (env_states, next_states), (torque, readings)

        readings = jax.vmap(read)(env_states)
        ctrl_states = [
            jax.vmap(c.begin, in_axes=(None, 0))(a, r)
            for c, a, r in zip(controllers, hl_actions, split(readings), strict=True)
        ]
        (env_states, _), trace = jax.lax.scan(substep, (env_states, ctrl_states), jnp.arange(SUBSTEPS))
        return env_states, trace

    state = jax.jit(env.reset)(jax.random.key(4))
    env_states = jax.tree.map(lambda x: jnp.broadcast_to(x, (sum(sizes), *x.shape)), state)
    final, (torques, readings) = rollout(env_states, params)
    torques, q, qd = np.asarray(torques), np.asarray(readings.q), np.asarray(readings.qd)
    assert torques.shape == (SUBSTEPS, sum(sizes), 1)
    assert np.all(np.isfinite(torques)) and np.all(np.abs(torques) <= 1.0)
    for leaf in jax.tree.leaves((final.obs, final.reward, final.pipeline_state.q, final.pipeline_state.qd)):
        assert np.all(np.isfinite(np.asarray(leaf)))

    offsets = dict(zip(controller_names(), np.cumsum([0, *sizes]), strict=False))
    kp, kd = env.joints.kp, env.joints.kd
    pd = offsets["pd"]
    np.testing.assert_allclose(
        torques[:, pd], np.clip(kp * (PI / 2 - q[:, pd]) - kd * qd[:, pd], -1, 1), rtol=1e-4, atol=1e-5
    )
    assert np.asarray(final.pipeline_state.q)[pd, 0] > q[0, pd, 0] + 0.01  # pd pulls towards the pi/2 target
    for name in ("torque", "torque_500hz"):
        np.testing.assert_array_equal(torques[:, offsets[name]], 0.5)
    for name in MLP_VARIANTS:
        rows = torques[:, offsets[name] : offsets[name] + population, 0]
        assert np.unique(rows[0]).size == population  # each env ran its own param set
        c = controllers[controller_names().index(name)]
        p0 = jax.tree.map(lambda x: x[0], params[controller_names().index(name)])
        r0 = JointReading(
            np.asarray(readings.obs)[0, offsets[name]], q[0, offsets[name]], qd[0, offsets[name]]
        )
        a = hl_actions[controller_names().index(name)]
        u, _ = c.apply(p0, c.begin(a, r0), a, r0, alpha)
        np.testing.assert_allclose(rows[0, 0], u[0], rtol=1e-5)
    assert isinstance(c.begin(a, r0), ControllerState)
