"""Adversarial inputs: every bad input gives a clear error naming the field, or the documented safe behaviour.

Groups: config, ``Command.create``, ``Measurement.create``, ``impedax.step`` shapes (eager and under jit),
run-time faults inside the compiled step (finite torque, nothing non-finite stored, the right flag,
recovery), the realtime controller, the CLI. Small n (3 joints); each compiled function is built once per
module.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import impedax as ix
from impedax.validation import InputTypeError

jax.config.update("jax_enable_x64", True)

N = 3
CFG = ix.ControllerConfig(n_joints=N, nullspace="dynamic", compensate_bias=True, delta_tau_max=0.5,
                          filter_pose=0.5, filter_stiffness=0.5, filter_nullspace=0.5, filter_wrench=0.5)
STEP = jax.jit(ix.step, static_argnums=0)


def _good(seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(N, N))
    meas = dict(q=rng.normal(size=N), dq=rng.normal(size=N), position=[0.3, 0.0, 0.5], orientation=[1.0, 0, 0, 0],
                jacobian=rng.normal(size=(6, N)), mass_matrix=a @ a.T + N * np.eye(N), bias=rng.normal(size=N))
    cmd = dict(position=[0.35, 0.05, 0.45], orientation=[0.9, 0.1, 0.0, 0.1], nullspace_q=np.zeros(N),
               stiffness=[400.0] * 3 + [40.0] * 3, nullspace_stiffness=5.0, wrench=[1.0, 0, 0, 0, 0, 0.2])
    return meas, cmd


MEAS, CMD = _good()
M0 = ix.Measurement.create(**MEAS)
C0 = ix.Command.create(**CMD)


@pytest.fixture(scope="module")
def warm_state():
    """A state after a few valid steps (non-zero rate-limiter memory)."""
    s = ix.init(CFG, C0, current=ix.Command.create(**{**CMD, "position": [0.3, 0.0, 0.5]}))
    for _ in range(3):
        _, s, info = STEP(CFG, s, M0, C0)
        assert not bool(info.fault)
    return s


def _finite_tree(t):
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(t))


# ---------------------------------------------------------------------------------------------- config

CONFIG_BAD = [
    (dict(n_joints=0), ValueError, "n_joints"),
    (dict(n_joints=-2), ValueError, "n_joints"),
    (dict(n_joints=7.0), InputTypeError, "n_joints"),
    (dict(n_joints="7"), InputTypeError, "n_joints"),
    (dict(n_joints=True), InputTypeError, "n_joints"),
    (dict(n_joints=None), InputTypeError, "n_joints"),
    (dict(update_frequency=0), ValueError, "update_frequency"),
    (dict(update_frequency=-1.0), ValueError, "update_frequency"),
    (dict(update_frequency=float("inf")), ValueError, "update_frequency"),
    (dict(update_frequency=float("nan")), ValueError, "update_frequency"),
    (dict(update_frequency="1000"), InputTypeError, "update_frequency"),
    (dict(update_frequency=1000 + 1j), InputTypeError, "update_frequency"),
    (dict(delta_tau_max=0.0), ValueError, "delta_tau_max"),
    (dict(delta_tau_max=-1.0), ValueError, "delta_tau_max"),
    (dict(delta_tau_max=float("nan")), ValueError, "delta_tau_max"),
    (dict(pinv_damping=float("inf")), ValueError, "pinv_damping"),
    (dict(pinv_damping=-0.1), ValueError, "pinv_damping"),
    (dict(rcond=float("nan")), ValueError, "rcond"),
    (dict(filter_pose=0.0), ValueError, "filter_pose"),
    (dict(filter_wrench=1.5), ValueError, "filter_wrench"),
    (dict(filter_stiffness=float("nan")), ValueError, "filter_stiffness"),
    (dict(filter_nullspace="0.5"), InputTypeError, "filter_nullspace"),
    (dict(nullspace="foo"), ValueError, "nullspace"),
    (dict(exact_solver="qr"), ValueError, "exact_solver"),
    (dict(stiffness_frame="tool"), ValueError, "stiffness_frame"),
    (dict(wrench_frame="world"), ValueError, "wrench_frame"),
    (dict(compensate_bias="false"), InputTypeError, "compensate_bias"),
    (dict(compensate_bias="True"), InputTypeError, "compensate_bias"),
    (dict(compensate_bias=None), InputTypeError, "compensate_bias"),
    (dict(stiffness_min=float("inf")), ValueError, "stiffness_min"),
    (dict(damping_max=float("-inf")), ValueError, "damping_max"),
    (dict(stiffness_min=10.0, stiffness_max=5.0), ValueError, "stiffness_min"),
    (dict(stiffness_min=-1.0), ValueError, "stiffness_min"),
    (dict(wrench_max=(1.0, 2.0)), ValueError, "wrench_max"),
    (dict(wrench_min=float("nan")), ValueError, "wrench_min"),
    (dict(damping_max="40"), InputTypeError, "damping_max"),
    (dict(nullspace_stiffness_min=float("inf")), ValueError, "nullspace_stiffness_min"),
    (dict(torque_limit=0.0), ValueError, "torque_limit"),
    (dict(torque_limit=(1.0, 2.0)), ValueError, "torque_limit"),
    (dict(torque_limit=float("-inf")), ValueError, "torque_limit"),
]


@pytest.mark.parametrize("kw,exc,field", CONFIG_BAD, ids=[f"{k}={v!r}" for kw, _, _ in CONFIG_BAD
                                                          for k, v in list(kw.items())[-1:]])
def test_bad_config(kw, exc, field):
    with pytest.raises(exc, match=f"ControllerConfig.{field}"):
        ix.ControllerConfig(**{"n_joints": N, **kw})


def test_config_accepts_numpy_scalars_and_normalises_them():
    a = ix.ControllerConfig(n_joints=np.int64(7), update_frequency=np.float32(500.0), compensate_bias=np.bool_(True))
    b = ix.ControllerConfig(n_joints=7, update_frequency=500.0, compensate_bias=True)
    assert a == b and hash(a) == hash(b) and type(a.n_joints) is int and a.compensate_bias is True


# ---------------------------------------------------------------------------------------------- Command.create

COMMAND_BAD = [
    ("position", [0.0, 0.0], ValueError, r"Command.position: expected shape \(3,\)"),
    ("position", "abc", InputTypeError, "Command.position"),
    ("position", [[0.0, 0.0, 0.5], [0.0]], InputTypeError, "Command.position"),
    ("orientation", [0.0, 0, 0, 0], ValueError, "Command.orientation: zero quaternion"),
    ("orientation", [1e-7, 0, 0, 0], ValueError, "Command.orientation: zero quaternion"),
    ("orientation", [1.0, 0, 0, np.nan], ValueError, "Command.orientation contains NaN"),
    ("orientation", [1.0, 0, 0], ValueError, "Command.orientation"),
    ("stiffness", [-1.0, 0, 0, 0, 0, 0], ValueError, "Command.stiffness must be >= 0"),
    ("stiffness", [1.0] * 5, ValueError, "Command.stiffness"),
    ("stiffness", [1 + 1j] * 6, InputTypeError, "Command.stiffness: expected real numbers, got complex"),
    ("damping_factors", -0.5, ValueError, "Command.damping_factors"),
    ("nullspace_stiffness", np.inf, ValueError, "Command.nullspace_stiffness contains NaN or inf"),
    ("nullspace_stiffness", "10", InputTypeError, "Command.nullspace_stiffness"),
    ("nullspace_damping_factor", -1.0, ValueError, "Command.nullspace_damping_factor must be >= 0"),
    ("wrench", [0.0] * 5, ValueError, "Command.wrench"),
    ("wrench", [np.nan] * 6, ValueError, "Command.wrench contains NaN"),
    ("damping", [1.0, 1, 1, 1, 1, -1], ValueError, "Command.damping must be >= 0"),
    ("nullspace_damping", -0.1, ValueError, "Command.nullspace_damping must be >= 0"),
    ("nullspace_q", ["a", "b", "c"], InputTypeError, "Command.nullspace_q"),
    ("nullspace_q", [0.0, np.nan, 0.0], ValueError, "Command.nullspace_q contains NaN"),
    ("nullspace_q", None, ValueError, "Command.nullspace_q is required"),
]


@pytest.mark.parametrize("field,value,exc,match", COMMAND_BAD, ids=[f"{c[0]}-{i}" for i, c in enumerate(COMMAND_BAD)])
def test_bad_command_create(field, value, exc, match):
    with pytest.raises(exc, match=match):
        ix.Command.create(**{**CMD, field: value})


# ---------------------------------------------------------------------------------------------- Measurement.create

_ASYM = np.eye(N) + np.triu(np.ones((N, N)), 1)
MEASUREMENT_BAD = [
    ("q", np.zeros(N - 1), r"Measurement.q: expected shape \(3,\) \(n = 3 from Measurement.jacobian\)"),
    ("dq", np.zeros(N + 1), r"Measurement.dq: expected shape \(3,\)"),
    ("jacobian", np.zeros((N, 6)), "Measurement.jacobian"),
    ("jacobian", np.zeros((7, N)), "Measurement.jacobian"),
    ("position", [0.0, 0.0], "Measurement.position"),
    ("orientation", [0.0, 0, 0, 0], "Measurement.orientation: zero quaternion"),
    ("q", [np.nan, 0, 0], "Measurement.q contains NaN"),
    ("position", [np.inf, 0, 0], "Measurement.position contains NaN or inf"),
    ("mass_matrix", _ASYM, "Measurement.mass_matrix is not symmetric"),
    ("mass_matrix", np.diag([1.0, -1.0, 1.0]), "Measurement.mass_matrix is not positive definite"),
    ("mass_matrix", np.eye(N + 1), "Measurement.mass_matrix"),
    ("bias", np.zeros(N + 2), "Measurement.bias"),
    ("q", [1j, 0, 0], "Measurement.q: expected real numbers, got complex"),
    ("dq", "fast", "Measurement.dq"),
]


@pytest.mark.parametrize("field,value,match", MEASUREMENT_BAD, ids=[f"{c[0]}-{i}" for i, c in enumerate(MEASUREMENT_BAD)])
def test_bad_measurement_create(field, value, match):
    with pytest.raises(ValueError, match=match):  # InputTypeError is a ValueError too
        ix.Measurement.create(**{**MEAS, field: value})


# ---------------------------------------------------------------------------------------------- step: shapes


def _m(**kw):
    return M0.replace(**{k: jnp.asarray(v) if v is not None else None for k, v in kw.items()})


def _c(**kw):
    return C0.replace(**{k: jnp.asarray(v) for k, v in kw.items()})


_S0 = ix.init(CFG, C0)
_S_OTHER = ix.init(ix.ControllerConfig(n_joints=N + 1), ix.Command.create(**{**CMD, "nullspace_q": np.zeros(N + 1)}))
_B2 = lambda t: jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), t)  # noqa: E731
_B3 = lambda t: jax.tree_util.tree_map(lambda x: jnp.stack([x, x, x]), t)  # noqa: E731

STEP_SHAPES_BAD = [
    # (state, measurement, command, match)
    ("q-short", _S0, _m(q=np.zeros(N - 1)), C0, r"Measurement.q: expected shape \(3,\)"),
    ("q-scalar", _S0, _m(q=0.0), C0, r"Measurement.q: expected shape \(3,\)"),
    ("dq-long", _S0, _m(dq=np.zeros(N + 1)), C0, r"Measurement.dq: expected shape \(3,\) .*got \(4,\)"),
    ("position", _S0, _m(position=np.zeros(2)), C0, r"Measurement.position: expected shape \(3,\)"),
    ("orientation", _S0, _m(orientation=np.zeros(3)), C0, r"Measurement.orientation: expected shape \(4,\)"),
    ("jacobian-T", _S0, _m(jacobian=np.zeros((N, 6))), C0, r"Measurement.jacobian: expected shape \(6, 3\)"),
    ("jacobian-square", _S0, _m(jacobian=np.zeros((6, 6))), C0, r"Measurement.jacobian: .*got \(6, 6\)"),
    ("jacobian-7x6", _S0, _m(jacobian=np.zeros((7, N))), C0, r"Measurement.jacobian: .*got \(7, 3\)"),
    ("mass-matrix-shape", _S0, _m(mass_matrix=np.eye(N - 1)), C0, r"Measurement.mass_matrix: expected shape \(3, 3\)"),
    ("bias-shape", _S0, _m(bias=np.zeros(1)), C0, r"Measurement.bias: expected shape \(3,\)"),
    ("mass-matrix-missing", _S0, _m(mass_matrix=None), C0, 'mass_matrix is required with .*dynamic'),
    ("bias-missing", _S0, _m(bias=None), C0, "bias is required with .*compensate_bias"),
    ("stiffness-5", _S0, M0, _c(stiffness=np.ones(5)), r"Command.stiffness: expected shape \(6,\)"),
    ("nullspace-q-1", _S0, M0, _c(nullspace_q=np.zeros(1)), r"Command.nullspace_q: expected shape \(3,\) .*got \(1,\)"),
    ("nullspace-q-4", _S0, M0, _c(nullspace_q=np.zeros(N + 1)), r"Command.nullspace_q: expected shape \(3,\)"),
    ("nullspace-stiffness-vector", _S0, M0, _c(nullspace_stiffness=np.ones(N)), "Command.nullspace_stiffness"),
    ("wrench-3", _S0, M0, _c(wrench=np.zeros(3)), r"Command.wrench: expected shape \(6,\)"),
    ("state-other-config", _S_OTHER, M0, C0, r"ControllerState.nullspace_q: expected shape \(3,\)"),
    ("state-tau-short", _S0.replace(tau=jnp.zeros(N - 1)), M0, C0, r"ControllerState.tau: expected shape \(3,\)"),
    ("batch-2-vs-3", _B3(_S0), _B2(M0), _B3(C0), r"ControllerState.position: expected shape \(3,\) or \(2, 3\)"),
    ("command-batch-3", _S0, _B2(M0), _B3(C0), r"Command.position: expected shape \(3,\) or \(2, 3\)"),
    ("measurement-mixed-batch", _S0, _B2(M0).replace(dq=jnp.zeros((3, N))), C0,
     r"Measurement.dq: expected shape \(2, 3\)"),
    ("measurement-unbatched-field", _S0, _B2(M0).replace(jacobian=M0.jacobian), C0,
     r"Measurement.jacobian: expected shape \(2, 6, 3\)"),
]


@pytest.mark.parametrize("jit", [False, True], ids=["eager", "jit"])
@pytest.mark.parametrize("name,state,meas,cmd,match", STEP_SHAPES_BAD, ids=[c[0] for c in STEP_SHAPES_BAD])
def test_step_rejects_bad_shapes(name, state, meas, cmd, match, jit):
    fn = STEP if jit else ix.step
    with pytest.raises(ValueError, match=match):
        fn(CFG, state, meas, cmd)


@pytest.mark.parametrize("args,match", [
    ((_S0, dict(q=1), C0), "expected a Measurement, got dict"),
    ((C0, M0, C0), "expected a ControllerState, got Command"),
    ((_S0, M0, M0), "expected a Command, got Measurement"),
    ((_S0, _m(q=jnp.zeros(N, jnp.complex64)), C0), "Measurement.q: expected a real floating-point array"),
], ids=["dict", "command-as-state", "measurement-as-command", "complex"])
def test_step_rejects_wrong_types(args, match):
    with pytest.raises(InputTypeError, match=match):
        ix.step(CFG, *args)


def test_step_rejects_wrong_filters_type():
    with pytest.raises(InputTypeError, match="filters must be a FilterParams"):
        ix.step(CFG, _S0, M0, C0, filters=(0.5, 0.5, 0.5, 0.5))


# ---------------------------------------------------------------------------------------------- step: faults

MEAS_FAULTS = [("q", 0, np.nan), ("q", 1, np.inf), ("dq", 2, np.nan), ("dq", 0, -np.inf),
               ("position", 1, np.nan), ("orientation", 0, np.nan), ("jacobian", (2, 1), np.nan),
               ("jacobian", (5, 0), np.inf), ("mass_matrix", (1, 1), np.nan), ("bias", 0, np.nan)]


@pytest.mark.parametrize("field,index,value", MEAS_FAULTS, ids=[f"{f}-{v}" for f, _, v in MEAS_FAULTS])
def test_measurement_fault_ramps_torque_to_zero_and_freezes_targets(warm_state, field, index, value):
    bad = M0.replace(**{field: getattr(M0, field).at[index].set(value)})
    tau, s, info = STEP(CFG, warm_state, bad, C0)
    assert bool(info.measurement_fault) and bool(info.fault) and not bool(info.ok)
    assert not bool(info.command_fault) and not bool(info.state_fault)
    assert _finite_tree(s) and _finite_tree(info) and np.all(np.isfinite(np.asarray(tau)))
    prev = np.asarray(warm_state.tau)
    expect_tau = prev - np.clip(prev, -CFG.delta_tau_max, CFG.delta_tau_max)  # one limiter step towards 0
    np.testing.assert_allclose(np.asarray(s.tau), expect_tau, atol=1e-12)
    bias = np.where(np.isfinite(np.asarray(bad.bias)), np.asarray(bad.bias), 0.0)  # bias kept where finite
    np.testing.assert_allclose(np.asarray(tau), expect_tau + bias, atol=1e-12)
    for k in ("position", "orientation", "stiffness", "damping", "nullspace_q", "wrench"):
        np.testing.assert_array_equal(np.asarray(getattr(s, k)), np.asarray(getattr(warm_state, k)), err_msg=k)


@pytest.mark.parametrize("quat", [[0.0, 0, 0, 0], [1e-8, 0, 0, 0]], ids=["zero", "tiny"])
def test_zero_measured_quaternion_is_a_fault_not_the_identity(warm_state, quat):
    tau, s, info = STEP(CFG, warm_state, _m(orientation=quat), C0)
    assert bool(info.measurement_fault)
    assert np.all(np.abs(np.asarray(s.tau)) <= np.abs(np.asarray(warm_state.tau)) + 1e-12)  # decaying


CMD_FAULTS = [("position", 0, np.nan), ("orientation", slice(None), 0.0), ("orientation", 2, np.nan),
              ("stiffness", 1, np.nan), ("stiffness", 4, -1.0), ("stiffness", 0, np.inf),
              ("nullspace_stiffness", (), -1.0), ("damping_factors", 3, np.nan),
              ("nullspace_damping_factor", (), -0.5), ("nullspace_q", 1, np.inf), ("wrench", 5, np.nan)]


def _set(x, index, value):
    return x.at[index].set(value) if index != () else jnp.asarray(value, x.dtype)


_HELD = {"position": "position", "orientation": "orientation", "stiffness": "stiffness",
         "nullspace_stiffness": "nullspace_stiffness", "nullspace_q": "nullspace_q", "wrench": "wrench"}


def _expected_command(state, field, index):
    """An independent valid command: the bad entry replaced by the state's current value of that target (the whole
    quaternion for the orientation); an invalid damping factor holds that damping entry (explicit damping)."""
    c = C0
    d = np.array(ix.damping_rule(C0.stiffness, C0.damping_factors))
    d_ns = np.array(ix.damping_rule(C0.nullspace_stiffness, C0.nullspace_damping_factor))
    if field in _HELD:
        cur = np.asarray(getattr(state, _HELD[field]))
        x = np.array(getattr(C0, field))
        if field == "orientation" or x.ndim == 0:
            x = cur
        else:
            x[index] = cur[index]
        c = c.replace(**{field: jnp.asarray(x)})
        if field == "stiffness":
            d[index] = np.asarray(state.damping)[index]
        if field == "nullspace_stiffness":
            d_ns = np.asarray(state.nullspace_damping)
    if field == "damping_factors":
        d[index] = np.asarray(state.damping)[index]
    if field == "nullspace_damping_factor":
        d_ns = np.asarray(state.nullspace_damping)
    return c.replace(damping=jnp.asarray(d), nullspace_damping=jnp.asarray(d_ns))


@pytest.mark.parametrize("field,index,value", CMD_FAULTS, ids=[f"{f}-{v}" for f, _, v in CMD_FAULTS])
def test_command_fault_holds_the_bad_targets_and_goes_on(warm_state, field, index, value):
    bad = C0.replace(**{field: _set(getattr(C0, field), index, value)})
    tau, s, info = STEP(CFG, warm_state, M0, bad)
    assert bool(info.command_fault) and bool(info.fault) and not bool(info.measurement_fault)
    assert _finite_tree(s) and _finite_tree(info)
    # the same step with an independent valid command holding exactly the bad entries
    tau_ref, s_ref, info_ref = STEP(CFG, warm_state, M0, _expected_command(warm_state, field, index))
    assert not bool(info_ref.fault)
    np.testing.assert_allclose(np.asarray(tau), np.asarray(tau_ref), rtol=1e-10, atol=1e-10)
    for k in ("position", "orientation", "stiffness", "damping", "nullspace_stiffness", "nullspace_damping",
              "nullspace_q", "wrench"):
        np.testing.assert_allclose(np.asarray(getattr(s, k)), np.asarray(getattr(s_ref, k)), rtol=1e-12,
                                   atol=1e-12, err_msg=k)
    # and the held entry really did not move
    if field in _HELD:
        held = np.asarray(getattr(s, _HELD[field])).reshape(-1)
        was = np.asarray(getattr(warm_state, _HELD[field])).reshape(-1)
        idx = slice(None) if field == "orientation" or np.ndim(getattr(C0, field)) == 0 else index
        np.testing.assert_allclose(held[idx], was[idx], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("field,value", [("tau", np.inf), ("position", np.nan), ("orientation", np.nan),
                                         ("stiffness", -5.0), ("nullspace_damping", np.nan)])
def test_state_fault_restarts_the_bad_entries(warm_state, field, value):
    x = getattr(warm_state, field)
    bad = warm_state.replace(**{field: x.at[0].set(value) if x.ndim else jnp.asarray(value, x.dtype)})
    tau, s, info = STEP(CFG, bad, M0, C0)
    assert bool(info.state_fault) and bool(info.fault)
    assert _finite_tree(s) and np.all(np.isfinite(np.asarray(tau)))
    # independent expectation: the same state with the bad entry set to the value init gives it (tau: 0)
    fresh = getattr(ix.init(CFG, C0), field)
    good = warm_state.replace(**{field: x.at[0].set(fresh.reshape(-1)[0]) if x.ndim else fresh})
    tau_ref, s_ref, _ = STEP(CFG, good, M0, C0)
    np.testing.assert_allclose(np.asarray(tau), np.asarray(tau_ref), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.tau), np.asarray(s_ref.tau), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("p", [float("nan"), 0.0, 1.5, -0.1], ids=["nan", "zero", "above-one", "negative"])
def test_bad_traced_filter_parameter_is_a_command_fault(warm_state, p):
    f = jax.tree_util.tree_map(jnp.asarray, ix.FilterParams(0.5, 0.5, p, 0.5))
    tau, s, info = STEP(CFG, warm_state, M0, C0, f)
    assert bool(info.command_fault) and _finite_tree(s)
    np.testing.assert_array_equal(np.asarray(s.position), np.asarray(warm_state.position))


def test_numeric_fault_from_overflow_holds_the_torque(warm_state):
    huge = C0.replace(stiffness=jnp.full(6, 1e308))  # finite, valid, but K e overflows
    tau, s, info = STEP(CFG, warm_state, _m(position=[1e10, 0, 0]), huge)
    assert bool(info.numeric_fault) and bool(info.fault) and not bool(info.measurement_fault)
    assert np.all(np.isfinite(np.asarray(tau))) and _finite_tree(s)


def test_one_nan_sample_does_not_latch_and_recovery_is_immediate(warm_state):
    """good, NaN, good, good: the steps after the NaN sample are finite, fault-free, and the state after the
    fault differs from the fault-free run only by the rate limiter's memory."""
    s, s_ref = warm_state, warm_state
    seq = [M0, _m(dq=[np.nan] * N), M0, M0]
    for k, m in enumerate(seq):
        tau, s, info = STEP(CFG, s, m, C0)
        assert np.all(np.isfinite(np.asarray(tau))) and _finite_tree(s)
        assert bool(info.fault) == (k == 1)
        if k != 1:
            _, s_ref, _ = STEP(CFG, s_ref, M0, C0)
    for k in ("position", "stiffness", "nullspace_q", "wrench"):  # targets: frozen one step, then as before
        assert np.all(np.isfinite(np.asarray(getattr(s, k))))
    np.testing.assert_allclose(np.asarray(s.position), np.asarray(s_ref.position), rtol=1e-12)


def test_faults_are_per_robot_in_a_batch(warm_state):
    sb = _B3(warm_state)
    mb = _B3(M0).replace(dq=_B3(M0).dq.at[1, 0].set(np.nan))
    cb = _B3(C0).replace(orientation=_B3(C0).orientation.at[2].set(0.0))
    tau, s, info = STEP(CFG, sb, mb, cb)
    np.testing.assert_array_equal(np.asarray(info.measurement_fault), [False, True, False])
    np.testing.assert_array_equal(np.asarray(info.command_fault), [False, False, True])
    np.testing.assert_array_equal(np.asarray(info.ok), [True, False, False])
    tau0, _, _ = STEP(CFG, warm_state, M0, C0)
    np.testing.assert_allclose(np.asarray(tau[0]), np.asarray(tau0), rtol=1e-12)  # robot 0 untouched
    assert _finite_tree(s) and np.all(np.isfinite(np.asarray(tau)))


def test_gradient_through_a_faulty_step_is_finite_and_nominal_gradient_unchanged(warm_state):
    """The double where: a NaN sample inside a scan gives a finite gradient (the faulty step contributes 0)."""
    def loss(k, dq_bad):
        c = C0.replace(stiffness=k)

        def body(s, dq):
            tau, s, _ = ix.step(CFG, s, M0.replace(dq=dq), c)
            return s, jnp.sum(tau ** 2)
        _, costs = jax.lax.scan(body, warm_state, jnp.stack([M0.dq, dq_bad, M0.dq]))
        return jnp.sum(costs)

    g_bad = jax.jit(jax.grad(loss))(C0.stiffness, M0.dq.at[0].set(np.nan))
    assert np.all(np.isfinite(np.asarray(g_bad)))
    # nominal path: the gradient equals central finite differences
    g = np.asarray(jax.jit(jax.grad(loss))(C0.stiffness, M0.dq))
    f = jax.jit(loss)
    h = 1e-4
    fd = [(f(C0.stiffness.at[i].add(h), M0.dq) - f(C0.stiffness.at[i].add(-h), M0.dq)) / (2 * h) for i in range(6)]
    np.testing.assert_allclose(g, np.asarray(fd), rtol=1e-5, atol=1e-8)


# ---------------------------------------------------------------------------------------------- realtime


@pytest.fixture(scope="module")
def rc():
    from impedax.realtime import RealtimeController

    cfg = ix.ControllerConfig(n_joints=N, delta_tau_max=0.5)
    return RealtimeController(cfg, C0)


def _rstep(ctrl, **kw):
    m = {**dict(q=MEAS["q"], dq=MEAS["dq"], position=MEAS["position"], orientation=MEAS["orientation"],
                jacobian=MEAS["jacobian"]), **kw}
    return ctrl.step(**{k: np.asarray(v, float) for k, v in m.items()})


@pytest.mark.parametrize("field,value,match", [
    ("q", np.zeros(1), r"Measurement.q: expected shape \(3,\), got \(1,\)"),
    ("q", np.zeros(N + 1), r"Measurement.q: expected shape \(3,\)"),
    ("dq", np.float64(0.0), r"Measurement.dq: expected shape \(3,\), got \(\)"),
    ("orientation", np.zeros(3), r"Measurement.orientation: expected shape \(4,\)"),
    ("jacobian", np.zeros((6, N - 1)), r"Measurement.jacobian: expected shape \(6, 3\)"),
    ("jacobian", np.zeros(6 * N), r"Measurement.jacobian: expected shape \(6, 3\)"),
])
def test_realtime_rejects_bad_shapes(rc, field, value, match):
    with pytest.raises(ValueError, match=match):
        _rstep(rc, **{field: value})


def test_realtime_rejects_bad_vectors_and_commands(rc):
    with pytest.raises(ValueError, match="measurement vector"):
        rc.step_vector(np.zeros(rc.measurement_layout.size + 1))
    with pytest.raises(ValueError, match="Command.stiffness must be >= 0"):
        rc.set_command(C0.replace(stiffness=-C0.stiffness))
    with pytest.raises(ValueError, match="step_joints"):
        rc.step_joints(np.zeros(N), np.zeros(N))


@pytest.mark.parametrize("field,value,flag", [
    ("dq", [np.nan, 0, 0], "measurement_fault"), ("q", [np.inf, 0, 0], "measurement_fault"),
    ("orientation", [0.0, 0, 0, 0], "measurement_fault"), ("position", [0, np.nan, 0], "measurement_fault"),
], ids=["dq-nan", "q-inf", "quat-zero", "position-nan"])
def test_realtime_faults_are_finite_flagged_and_recover(rc, field, value, flag):
    rc.reset()
    for _ in range(3):
        _rstep(rc)
    assert rc.ok
    prev = rc.state.tau.copy()
    tau = _rstep(rc, **{field: value})
    assert np.all(np.isfinite(tau)) and not rc.ok and rc.faults[flag] and rc.faults["fault"]
    np.testing.assert_allclose(tau, prev - np.clip(prev, -0.5, 0.5), atol=1e-12)
    assert np.all(np.isfinite(rc.state_vector))
    tau = _rstep(rc)
    assert rc.ok and not any(rc.faults.values()) and np.all(np.isfinite(tau))


def test_realtime_unvalidated_command_vector_with_nan_is_a_command_fault(rc):
    rc.reset()
    _rstep(rc)
    before = rc.state
    vec = rc.command_layout.pack(C0, rc.dtype)
    vec[rc.command_layout.offsets()["stiffness"]] = np.nan
    rc.set_command_vector(vec)
    tau = _rstep(rc)
    assert rc.faults["command_fault"] and np.all(np.isfinite(tau))
    np.testing.assert_array_equal(rc.state.stiffness, before.stiffness)  # all NaN: every entry held
    rc.set_command(C0)
    _rstep(rc)
    assert rc.ok


# ---------------------------------------------------------------------------------------------- CLI


def _cli(argv, capsys):
    from impedax.cli import main

    code = main(argv)
    return code, capsys.readouterr().err


def test_cli_delta_tau_max_zero_exits_2(tmp_path, capsys):
    code, err = _cli(["demo", "--delta-tau-max", "0", "--out", str(tmp_path)], capsys)
    assert code == 2 and "delta-tau-max" in err


def test_cli_config_value_of_wrong_type_names_the_key(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"envs": "many"}))
    code, err = _cli(["demo", "--config", str(cfg), "--out", str(tmp_path)], capsys)
    assert code == 2 and "envs" in err and "unrecognized arguments" not in err


def test_cli_unknown_config_key_names_it(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"stepz": 10}))
    code, err = _cli(["demo", "--config", str(cfg), "--out", str(tmp_path)], capsys)
    assert code == 2 and "stepz" in err


def test_cli_misspelt_gains_key_is_an_error_naming_it(tmp_path, capsys):
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({"stiffness": [500.0] * 3 + [50.0] * 3, "dampng_factors": [1.0] * 6}))
    code, err = _cli(["evaluate", "--gains", str(gains), "--out", str(tmp_path)], capsys)
    assert code == 2 and "dampng_factors" in err
