"""The control law against an independent NumPy transcription of the reference C++ library (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import impedax as ix
from impedax import nullspace as ns
from reference_impl import ReferenceController

jax.config.update("jax_enable_x64", True)

STEP = jax.jit(ix.step, static_argnums=0)
# the projectors jitted (one compile per shape; eagerly every primitive is dispatched, and compiled, on its own)
PROJECT_EXACT = jax.jit(ns.project_exact, static_argnums=2)
PROJECT_EXACT_CHOLESKY = jax.jit(ns.project_exact_cholesky, static_argnums=2)
PROJECT_DYNAMIC = jax.jit(ns.project_dynamic, static_argnums=3)
PROJECTOR_EXACT = jax.jit(ns.projector_exact)


def rand_quat(rng, scale=None):
    q = rng.normal(size=4)
    return q * (rng.uniform(0.2, 3.0) if scale is None else scale) / np.linalg.norm(q)


def rand_case(rng, n=7, singular=False):
    J = rng.normal(size=(6, n))
    if singular:  # rank-deficient Jacobian plus a little noise
        J[:, -2:] = J[:, :2] @ rng.normal(size=(2, 2))
        J[3] = J[4] * 0.7
        J += 1e-9 * rng.normal(size=J.shape)
    meas = dict(q=rng.normal(size=n), dq=rng.normal(size=n), position=rng.normal(size=3) * 0.3,
                orientation=rand_quat(rng), jacobian=J, bias=rng.normal(size=n) * 5)
    cmd = dict(position=rng.normal(size=3) * 0.3, orientation=rand_quat(rng),
               stiffness=rng.uniform(0, 800, 6), nullspace_stiffness=rng.uniform(0, 30),
               damping_factors=rng.uniform(0, 2, 6), nullspace_damping_factor=rng.uniform(0, 2),
               nullspace_q=rng.normal(size=n), wrench=rng.normal(size=6) * 5)
    if rng.uniform() < 0.3:
        cmd["damping"] = rng.uniform(0, 60, 6)
        cmd["nullspace_damping"] = rng.uniform(0, 5)
    return meas, cmd


def to_ix(meas, cmd):
    m = ix.Measurement.create(**meas)
    c = ix.Command.create(**cmd)
    return m, c


def rand_config(rng, n=7, **kw):
    ps = [1.0 if rng.uniform() < 0.2 else float(rng.uniform(0.01, 1.0)) for _ in range(4)]
    return dict(n_joints=n, update_frequency=float(rng.choice([100.0, 500.0, 1000.0])), filter_nullspace=ps[0],
                filter_stiffness=ps[1], filter_pose=ps[2], filter_wrench=ps[3],
                delta_tau_max=float(rng.choice([0.05, 1.0, 1e6])), **kw)


def ref_for(cfg: ix.ControllerConfig, sat=None):
    return ReferenceController(cfg.n_joints, cfg.update_frequency, cfg.filter_nullspace, cfg.filter_stiffness,
                               cfg.filter_pose, cfg.filter_wrench, cfg.delta_tau_max, cfg.pinv_damping, sat=sat,
                               compensate_bias=cfg.compensate_bias)


def assert_close(a, b, rtol=1e-10, what=""):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(1.0, float(np.max(np.abs(b)))) if b.size else 1.0
    err = float(np.max(np.abs(a - b))) / scale if b.size else 0.0
    assert err <= rtol, f"{what}: relative error {err:.3e} > {rtol:.1e}\n{a}\n{b}"


def compare_state(state, ref_state):
    for k in ("position", "stiffness", "damping", "nullspace_stiffness", "nullspace_damping", "nullspace_q",
              "wrench", "tau"):
        assert_close(getattr(state, k), ref_state[k], what=k)
    # orientation: same rotation (sign-free)
    q, qr = np.asarray(state.orientation), ref_state["orientation"]
    assert min(np.abs(q - qr).max(), np.abs(q + qr).max()) < 1e-10


@pytest.mark.parametrize("seed", range(6))
def test_matches_reference_random_cases(seed):
    """Hundreds of random single steps (random state, targets, filters, rate limits) equal the reference.

    Half the cases pass the filter parameters as traced arrays (``filters=``), half as static config values.
    """
    rng = np.random.default_rng(seed)
    n = (6, 7, 9, 7, 7, 12)[seed]
    base = rand_config(rng, n, compensate_bias=seed % 2 == 0)
    for case in range(24):
        cfg = ix.ControllerConfig(**base)
        traced = case % 2 == 0
        if traced:  # new random filter parameters, traced: no recompilation
            ps = [1.0 if rng.uniform() < 0.2 else float(rng.uniform(0.01, 1.0)) for _ in range(4)]
            cfg = cfg.replace(filter_nullspace=ps[0], filter_stiffness=ps[1], filter_pose=ps[2], filter_wrench=ps[3])
        meas, cmd = rand_case(rng, n, singular=case % 5 == 0)
        _, start = rand_case(rng, n)
        ref = ref_for(cfg)
        m, c = to_ix(meas, cmd)
        state = ix.init(cfg, c, current=ix.Command.create(**start))
        rstate = ref.init(start)
        rstate["tau"] = rng.normal(size=n) * 3
        state = state.replace(tau=jnp.asarray(rstate["tau"]))
        if traced:
            filters = jax.tree_util.tree_map(jnp.asarray, ix.FilterParams.from_config(cfg))
            tau, state, info = STEP(ix.ControllerConfig(**base), state, m, c, filters)
        else:
            tau, state, info = STEP(cfg, state, m, c)
        rtau, rstate, rinfo = ref.step(rstate, meas, cmd)
        assert_close(tau, rtau, what="tau")
        for k in rinfo:
            assert_close(getattr(info, k), rinfo[k], what=k)
        compare_state(state, rstate)


def test_multistep_sequences():
    """Filter ramps, slerp across the hemisphere, rate-limiter saturation, near-singular Jacobians."""
    rng = np.random.default_rng(42)
    for seq in range(8):
        n = 7
        cfg = ix.ControllerConfig(n_joints=n, update_frequency=1000.0, filter_pose=0.3, filter_stiffness=0.2,
                                  filter_nullspace=0.05, filter_wrench=0.5, delta_tau_max=0.5)
        ref = ref_for(cfg)
        meas, cmd = rand_case(rng, n, singular=seq % 2 == 1)
        _, start = rand_case(rng, n)
        # the target orientation lies in the opposite hemisphere of the start (negative dot product)
        if np.dot(cmd["orientation"], start["orientation"]) > 0:
            cmd["orientation"] = -cmd["orientation"]
        m, c = to_ix(meas, cmd)
        state = ix.init(cfg, c, current=ix.Command.create(**start))
        rstate = ref.init(start)
        saturated = 0
        for k in range(60):
            if k == 30:  # a step change of every target mid-sequence
                _, cmd = rand_case(rng, n)
                m, c = to_ix(meas, cmd)
            meas["q"] = meas["q"] + 0.001 * meas["dq"]
            m = m.replace(q=jnp.asarray(meas["q"]))
            prev = np.asarray(state.tau)
            tau, state, info = STEP(cfg, state, m, c)
            rtau, rstate, _ = ref.step(rstate, meas, cmd)
            assert_close(tau, rtau, what=f"tau step {k}")
            compare_state(state, rstate)
            # the rate limiter: the torque moves at most delta_tau_max per step, and exactly that much on the
            # joints whose desired change is larger (saturation), to the desired torque on the others
            step_ = np.asarray(state.tau) - prev
            want = np.asarray(info.tau_desired) - prev
            sat = np.abs(want) > cfg.delta_tau_max
            assert np.all(np.abs(step_) <= cfg.delta_tau_max + 1e-12)
            np.testing.assert_allclose(step_[sat], np.sign(want[sat]) * cfg.delta_tau_max, atol=1e-12)
            np.testing.assert_allclose(step_[~sat], want[~sat], atol=1e-12)
            saturated += int(sat.any())
        assert saturated > 0  # it really was limiting


def test_rate_limiter_saturates():
    rng = np.random.default_rng(3)
    cfg = ix.ControllerConfig(n_joints=7, delta_tau_max=0.25)
    meas, cmd = rand_case(rng)
    m, c = to_ix(meas, cmd)
    state = ix.init(cfg, c)
    prev = np.zeros(7)
    for _ in range(5):
        tau, state, info = STEP(cfg, state, m, c)
        assert np.all(np.abs(np.asarray(tau) - prev) <= 0.25 + 1e-12)
        prev = np.asarray(tau)
    assert np.max(np.abs(np.asarray(info.tau_desired) - prev)) > 0.25  # it really was limiting


def test_filter_parameter_is_fraction_after_one_second():
    for p, f in ((0.1, 1000.0), (0.5, 500.0), (0.9, 1000.0)):
        cfg = ix.ControllerConfig(n_joints=7, update_frequency=f, filter_stiffness=p)
        c0 = ix.Command.create([0, 0, 0], [1, 0, 0, 0], np.zeros(7), stiffness=0.0)
        c1 = c0.replace(stiffness=jnp.full(6, 100.0))
        state = jax.jit(lambda s: jax.lax.fori_loop(0, int(f), lambda i, s: ix.filter_targets(cfg, s, c1), s))(
            ix.init(cfg, c0))
        np.testing.assert_allclose(np.asarray(state.stiffness) / 100.0, p, atol=2e-3 * max(1, p * 5))


def test_nullspace_target_uses_its_own_filter_even_when_stiffness_unfiltered():
    """The C++ library copies the nullspace target when filter_stiffness == 1; impedax does not."""
    cfg = ix.ControllerConfig(n_joints=7, filter_stiffness=1.0, filter_nullspace=0.1)
    c0 = ix.Command.create([0, 0, 0], [1, 0, 0, 0], np.zeros(7))
    c1 = c0.replace(nullspace_q=jnp.ones(7))
    state = ix.filter_targets(cfg, ix.init(cfg, c0), c1)
    a = ix.filters.filter_coefficient(0.1, 1000.0)
    np.testing.assert_allclose(np.asarray(state.nullspace_q), a, rtol=1e-12)
    assert a < 0.01


def test_orientation_error_sign_and_scale_invariant():
    rng = np.random.default_rng(5)
    for _ in range(50):
        q, qd = rand_quat(rng), rand_quat(rng)
        e = np.asarray(ix.orientation.orientation_error(jnp.asarray(q), jnp.asarray(qd)))
        for s1, s2 in ((-1, 1), (1, -2.5), (-0.3, -4)):
            e2 = np.asarray(ix.orientation.orientation_error(jnp.asarray(s1 * q), jnp.asarray(s2 * qd)))
            np.testing.assert_allclose(e2, e, atol=1e-12)
        assert np.linalg.norm(e) <= np.pi + 1e-12
        # rotation vector of R R_d^T, checked through rotation matrices
        from reference_impl import qmatrix
        R_err = qmatrix(q) @ qmatrix(qd).T
        angle = np.linalg.norm(e)
        axis = e / angle
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        np.testing.assert_allclose(R, R_err, atol=1e-10)


# --- jit / vmap / scan / grad -------------------------------------------------------------------------------


def batch_of(rng, B, n=7):
    cases = [rand_case(rng, n) for _ in range(B)]
    stack = lambda dicts: {k: np.stack([d[k] for d in dicts]) for k in dicts[0] if k not in ("damping",  # noqa
                                                                                                  "nullspace_damping")}
    return stack([c[0] for c in cases]), stack([c[1] for c in cases])


def test_batched_equals_per_robot_and_vmap():
    rng = np.random.default_rng(7)
    cfg = ix.ControllerConfig(n_joints=7, delta_tau_max=0.5)
    meas, cmd = batch_of(rng, 12)
    m, c = to_ix(meas, cmd)
    state = ix.init(cfg, c)
    tau_b, state_b, _ = STEP(cfg, state, m, c)
    tau_v, state_v, _ = jax.jit(jax.vmap(lambda s, mm, cc: ix.step(cfg, s, mm, cc)))(state, m, c)
    np.testing.assert_allclose(tau_b, tau_v, rtol=1e-13, atol=1e-13)
    for i in range(12):
        sl = lambda t: jax.tree_util.tree_map(lambda x: x[i], t)  # noqa: E731
        tau_i, _, _ = STEP(cfg, sl(state), sl(m), sl(c))
        np.testing.assert_allclose(tau_b[i], tau_i, rtol=1e-12, atol=1e-12)
    # a 2-D batch shape, and an unbatched command broadcast over the batch
    m2 = jax.tree_util.tree_map(lambda x: x.reshape((3, 4) + x.shape[1:]), m)
    s2 = jax.tree_util.tree_map(lambda x: x.reshape((3, 4) + x.shape[1:]), state)
    c2 = jax.tree_util.tree_map(lambda x: x.reshape((3, 4) + x.shape[1:]), c)
    tau2, _, info2 = STEP(cfg, s2, m2, c2)
    np.testing.assert_allclose(tau2.reshape(12, 7), tau_b, rtol=1e-12, atol=1e-12)
    assert info2.pose_error.shape == (3, 4, 6)
    c_single = jax.tree_util.tree_map(lambda x: x[0], c)
    tau_bc, _, _ = STEP(cfg, ix.init(cfg, c_single), m, c_single)
    assert tau_bc.shape == (12, 7)


def test_scan_equals_python_loop():
    rng = np.random.default_rng(8)
    cfg = ix.ControllerConfig(n_joints=7, filter_pose=0.5)
    meas, cmd = rand_case(rng)
    m, c = to_ix(meas, cmd)
    state0 = ix.init(cfg, c, current=ix.Command.create(**rand_case(rng)[1]))

    def body(s, _):
        tau, s, _ = ix.step(cfg, s, m, c)
        return s, tau

    _, taus = jax.jit(lambda s: jax.lax.scan(body, s, None, length=20))(state0)
    s = state0
    for k in range(20):
        tau, s, _ = STEP(cfg, s, m, c)
        np.testing.assert_allclose(taus[k], tau, rtol=1e-12, atol=1e-12)


def central_fd(f, x, h=1e-6):
    x = np.asarray(x, float)
    g = np.zeros((np.size(f(x)), x.size))
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        g[:, i] = (np.asarray(f(x + e)) - np.asarray(f(x - e))).ravel() / (2 * h)
    return g


@pytest.mark.parametrize("field", ["stiffness", "damping_factors", "position", "orientation", "nullspace_stiffness",
                                   "wrench"])
def test_gradients_match_finite_differences(field):
    rng = np.random.default_rng(11)
    cfg = ix.ControllerConfig(n_joints=7, delta_tau_max=float("inf"), filter_pose=0.3, filter_stiffness=1.0,
                              filter_wrench=1.0)
    meas, cmd = rand_case(rng)
    cmd.pop("damping", None), cmd.pop("nullspace_damping", None)
    cmd["stiffness"] = rng.uniform(50, 500, 6)
    cmd["nullspace_stiffness"] = 12.0
    m, c = to_ix(meas, cmd)
    start = ix.Command.create(**rand_case(rng)[1]).replace(damping=None, nullspace_damping=None)

    def torque(x):
        cc = c.replace(**{field: jnp.asarray(x)})
        state = ix.init(cfg, cc, current=start)
        tau, state, _ = ix.step(cfg, state, m, cc)
        tau2, _, _ = ix.step(cfg, state, m, cc)  # two steps: the derivative passes through the state
        return tau2

    x0 = np.asarray(getattr(c, field))
    jac = np.asarray(jax.jit(jax.jacfwd(torque))(jnp.asarray(x0))).reshape(7, -1)
    jac_rev = np.asarray(jax.jit(jax.jacrev(torque))(jnp.asarray(x0))).reshape(7, -1)
    fd = central_fd(jax.jit(torque), x0)
    scale = np.max(np.abs(fd)) + 1e-12
    assert np.max(np.abs(jac - fd)) / scale < 1e-6, (jac, fd)
    np.testing.assert_allclose(jac_rev, jac, rtol=1e-10, atol=1e-10 * scale)


def test_gradients_finite_at_edge_cases():
    """Zero stiffness (kinesthetic teaching), zero orientation error, singular Jacobian: finite derivatives."""
    cfg = ix.ControllerConfig(n_joints=7, nullspace="damped")
    q = jnp.zeros(7)
    J = jnp.zeros((6, 7)).at[0, 0].set(1.0)  # rank 1
    m = ix.Measurement.create(q=q, dq=jnp.ones(7) * 0.1, position=[0.1, 0, 0.4], orientation=[1, 0, 0, 0], jacobian=J)
    for cfg_ in (cfg, cfg.replace(nullspace="exact"), cfg.replace(stiffness_frame="end_effector")):
        def loss(k, pos, quat, zeta):
            c = ix.Command(position=pos, orientation=quat, stiffness=k, nullspace_stiffness=k[0],
                           damping_factors=zeta, nullspace_damping_factor=zeta[0], nullspace_q=jnp.zeros(7),
                           wrench=jnp.zeros(6))
            s = ix.init(cfg_, c)
            tau, _, _ = ix.step(cfg_, s, m, c)
            return jnp.sum(tau ** 2) + jnp.sum(tau)
        args = (jnp.zeros(6), jnp.array([0.1, 0, 0.4]), jnp.array([1.0, 0, 0, 0]), jnp.ones(6))
        grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)
        for g in grads:
            assert np.all(np.isfinite(np.asarray(g))), (cfg_.nullspace, grads)
        tau, _, _ = STEP(cfg_, ix.init(cfg_, ix.Command.hold(m, stiffness=0.0)), m, ix.Command.hold(m))
        assert np.all(np.isfinite(np.asarray(tau)))


# --- options -------------------------------------------------------------------------------------------------


def test_saturation_clamps_filtered_gains_and_matches_reference():
    rng = np.random.default_rng(13)
    sat = dict(stiffness_min=(100.0,) * 3 + (5.0,) * 3, stiffness_max=(400, 400, 400, 30, 30, 30), damping_min=5.0,
               damping_max=40.0, nullspace_stiffness_min=1.0, nullspace_stiffness_max=8.0,
               nullspace_damping_min=0.5, nullspace_damping_max=3.0, wrench_min=-2.0, wrench_max=(3, 3, 3, 1, 1, 1))
    cfg = ix.ControllerConfig(n_joints=7, filter_stiffness=1.0, filter_wrench=1.0, **sat)
    ref = ref_for(cfg, sat={k: np.asarray(v, float) for k, v in sat.items()})
    for _ in range(20):
        meas, cmd = rand_case(rng)
        m, c = to_ix(meas, cmd)
        state = ix.init(cfg, c)
        tau, state, _ = STEP(cfg, state, m, c)
        rtau, rstate, _ = ref.step(ref.init(cmd), meas, cmd)
        assert_close(tau, rtau, what="tau")
        compare_state(state, rstate)
        assert np.all(np.asarray(state.stiffness)[:3] >= 100.0 - 1e-12)
        assert np.all(np.asarray(state.stiffness)[3:] <= 30.0 + 1e-12)
        assert np.all((np.asarray(state.damping) >= 5 - 1e-12) & (np.asarray(state.damping) <= 40 + 1e-12))
        assert 1.0 <= float(state.nullspace_stiffness) <= 8.0
        assert np.all(np.asarray(state.wrench) >= -2.0 - 1e-12)


def test_exact_projector_annihilates_task_space():
    rng = np.random.default_rng(17)
    for n in (6, 7, 9, 12):
        for singular in (False, True):
            J = jnp.asarray(rand_case(rng, n, singular=singular)[0]["jacobian"])
            tau0 = jnp.asarray(rng.normal(size=n))
            N = np.asarray(PROJECTOR_EXACT(J))
            # the orthogonal projector onto null(J): trace = dimension of the nullspace = n - rank J
            rank = np.linalg.matrix_rank(np.asarray(J), tol=1e-6 * np.linalg.norm(np.asarray(J), 2))
            assert abs(np.trace(N) - (n - rank)) < 1e-9, (n, singular, np.trace(N), rank)
            np.testing.assert_allclose(N, np.eye(n) - np.linalg.pinv(np.asarray(J), rcond=1e-6) @ np.asarray(J),
                                       atol=1e-7 if singular else 1e-10)
            np.testing.assert_allclose(J @ N, 0, atol=1e-7 if singular else 1e-12)
            np.testing.assert_allclose(N @ N, N, atol=1e-12)
            np.testing.assert_allclose(N, N.T, atol=1e-12)
            t = np.asarray(PROJECT_EXACT(J, tau0, 1e-6))
            np.testing.assert_allclose(np.asarray(J) @ t, 0, atol=1e-7 if singular else 1e-11)
            # a torque already in the nullspace passes unchanged
            np.testing.assert_allclose(PROJECT_EXACT(J, jnp.asarray(N @ np.asarray(tau0)), 1e-6),
                                       N @ np.asarray(tau0), atol=1e-11)
    # the damped (reference) projector leaks into the task space: what "exact" fixes
    J = jnp.asarray(rand_case(rng, 7)[0]["jacobian"])
    leak = np.asarray(J) @ np.asarray(ns.project_damped(J, jnp.ones(7), 0.2))
    assert np.linalg.norm(leak) > 1e-4


def test_dynamic_projector_leaves_task_acceleration_unchanged():
    rng = np.random.default_rng(19)
    for _ in range(10):
        n = 7
        A = rng.normal(size=(n, n))
        M = A @ A.T + n * np.eye(n)
        J = rng.normal(size=(6, n))
        tau0 = rng.normal(size=n)
        t = np.asarray(PROJECT_DYNAMIC(jnp.asarray(J), jnp.asarray(tau0), jnp.asarray(M), 1e-9))
        # the task-space acceleration J M^-1 tau is unchanged by adding the projected torque
        np.testing.assert_allclose(J @ np.linalg.solve(M, t), 0, atol=1e-10)
        # the closed form (Khatib): N^T = I - J^T (J M^-1 J^T)^-1 J M^-1 (the zero map also passes the line above)
        Minv = np.linalg.inv(M)
        NT = np.eye(n) - J.T @ np.linalg.solve(J @ Minv @ J.T, J @ Minv)
        np.testing.assert_allclose(t, NT @ tau0, rtol=1e-9, atol=1e-10)
        # its rank is n - rank J (= 1 here): probing with the basis vectors gives the matrix
        cols = np.stack([np.asarray(PROJECT_DYNAMIC(jnp.asarray(J), jnp.asarray(e), jnp.asarray(M), 1e-9))
                         for e in np.eye(n)], axis=1)
        assert np.linalg.matrix_rank(cols, tol=1e-8) == n - 6
        # with M = I it is the exact (orthogonal) projector
        t_id = np.asarray(PROJECT_DYNAMIC(jnp.asarray(J), jnp.asarray(tau0), jnp.eye(n), 1e-9))
        np.testing.assert_allclose(t_id, np.asarray(PROJECT_EXACT(jnp.asarray(J), jnp.asarray(tau0), 1e-9)),
                                   rtol=1e-9, atol=1e-10)
        # and through the controller: tau_nullspace of step() in dynamic mode
    cfg = ix.ControllerConfig(n_joints=7, nullspace="dynamic")
    meas, cmd = rand_case(rng)
    meas["mass_matrix"] = M
    m, c = to_ix(meas, cmd)
    _, _, info = STEP(cfg, ix.init(cfg, c), m, c)
    J = meas["jacobian"]
    np.testing.assert_allclose(J @ np.linalg.solve(M, np.asarray(info.tau_nullspace)), 0, atol=1e-10)
    with pytest.raises(ValueError, match="mass_matrix"):
        ix.validate(cfg, measurement=m.replace(mass_matrix=None))


def test_saturation_after_the_filter_with_filters_below_one():
    """With p < 1 the order matters: impedax (as the reference) filters, then saturates, and the next step filters
    from the saturated value. Several steps against the reference, and against the other order done by hand."""
    rng = np.random.default_rng(14)
    sat = dict(stiffness_max=300.0, stiffness_min=50.0, damping_max=20.0, nullspace_stiffness_max=4.0,
               wrench_max=1.0, wrench_min=-1.0)
    cfg = ix.ControllerConfig(n_joints=7, filter_stiffness=0.3, filter_wrench=0.3, update_frequency=1.0, **sat)
    ref = ref_for(cfg, sat={k: np.asarray(v, float) for k, v in sat.items()})
    meas, cmd = rand_case(rng)
    cmd.pop("damping", None), cmd.pop("nullspace_damping", None)
    cmd["wrench"] = np.array([5.0, -5, 0.5, 5, -5, 0.5])
    _, start = rand_case(rng)
    start.pop("damping", None), start.pop("nullspace_damping", None)
    start["stiffness"] = np.full(6, 100.0)
    state, rstate = ix.init(cfg, ix.Command.create(**start)), ref.init(start)
    a = ix.filters.filter_coefficient(0.3, 1.0)
    k_other = np.full(6, 100.0)  # the other order: filter the unsaturated value, saturate only what is used
    for k in range(12):  # up past the limit, then back down: the orders differ on the way down
        cmd["stiffness"] = np.full(6, 800.0 if k < 8 else 100.0)
        m, c = to_ix(meas, cmd)
        tau, state, _ = STEP(cfg, state, m, c)
        rtau, rstate, _ = ref.step(rstate, meas, cmd)
        assert_close(tau, rtau, what=f"tau step {k}")
        compare_state(state, rstate)
        k_other = (1 - a) * k_other + a * cmd["stiffness"]
    other = np.clip(k_other, 50.0, 300.0)
    assert np.max(np.abs(np.asarray(state.stiffness) - other)) > 10.0  # the two orders differ here


def test_bias_added_after_rate_limiter():
    rng = np.random.default_rng(23)
    cfg = ix.ControllerConfig(n_joints=7, compensate_bias=True, delta_tau_max=0.1)
    meas, cmd = rand_case(rng)
    m, c = to_ix(meas, cmd)
    tau, state, info = STEP(cfg, ix.init(cfg, c), m, c)
    np.testing.assert_allclose(tau, np.asarray(state.tau) + meas["bias"], rtol=1e-12)
    assert np.all(np.abs(np.asarray(state.tau)) <= 0.1 + 1e-12)  # the limiter never sees the bias
    np.testing.assert_allclose(info.tau_bias, meas["bias"])


def test_end_effector_frame_wrench_and_stiffness():
    rng = np.random.default_rng(29)
    meas, cmd = rand_case(rng)
    cmd.pop("damping", None), cmd.pop("nullspace_damping", None)
    m, c = to_ix(meas, cmd)
    from reference_impl import qmatrix
    R = qmatrix(meas["orientation"])
    base = dict(n_joints=7, delta_tau_max=float("inf"), filter_wrench=1.0, filter_stiffness=1.0)
    # wrench: an end-effector-frame wrench equals the rotated root-frame wrench
    _, _, info_ee = STEP(ix.ControllerConfig(wrench_frame="end_effector", **base), ix.init(ix.ControllerConfig(**base), c), m, c)
    w = np.asarray(cmd["wrench"])
    c_root = c.replace(wrench=jnp.asarray(np.concatenate([R @ w[:3], R @ w[3:]])))
    _, _, info_root = STEP(ix.ControllerConfig(**base), ix.init(ix.ControllerConfig(**base), c_root), m, c_root)
    np.testing.assert_allclose(info_ee.tau_wrench, info_root.tau_wrench, rtol=1e-12, atol=1e-12)
    # stiffness: K_root = R diag(k) R^T blockwise
    cfg_ee = ix.ControllerConfig(stiffness_frame="end_effector", **base)
    _, _, info = STEP(cfg_ee, ix.init(cfg_ee, c), m, c)
    err, J = np.asarray(info.pose_error), meas["jacobian"]
    k = np.asarray(cmd["stiffness"])
    d = np.asarray(cmd["damping_factors"]) * 2 * np.sqrt(k)
    blk = lambda v: np.block([[R @ np.diag(v[:3]) @ R.T, np.zeros((3, 3))],  # noqa: E731
                              [np.zeros((3, 3)), R @ np.diag(v[3:]) @ R.T]])
    expect = J.T @ (-blk(k) @ err - blk(d) @ (J @ meas["dq"]))
    np.testing.assert_allclose(info.tau_task, expect, rtol=1e-10, atol=1e-10)
    # isotropic stiffness is frame-independent
    c_iso = c.replace(stiffness=jnp.full(6, 300.0), damping_factors=jnp.ones(6))
    t1 = STEP(cfg_ee, ix.init(cfg_ee, c_iso), m, c_iso)[2].tau_task
    t2 = STEP(ix.ControllerConfig(**base), ix.init(ix.ControllerConfig(**base), c_iso), m, c_iso)[2].tau_task
    np.testing.assert_allclose(t1, t2, rtol=1e-10, atol=1e-10)


def test_torque_limit_clips_output():
    """The limit applies to the final torque (after the bias), not to the rate limiter's memory: against the
    reference transcription (which has no limit) clipped independently."""
    rng = np.random.default_rng(31)
    lim = np.array([2.0] * 4 + [0.5] * 3)
    for delta in (float("inf"), 0.7):
        cfg = ix.ControllerConfig(n_joints=7, torque_limit=tuple(lim), delta_tau_max=delta, compensate_bias=True,
                                  filter_stiffness=0.5)
        ref = ref_for(cfg)
        meas, cmd = rand_case(rng)
        m, c = to_ix(meas, cmd)
        state, rstate = ix.init(cfg, c), ref.init(cmd)
        clipped = 0
        for _ in range(4):
            tau, state, info = STEP(cfg, state, m, c)
            rtau, rstate, _ = ref.step(rstate, meas, cmd)
            assert_close(tau, np.clip(rtau, -lim, lim), what="clipped tau")
            assert_close(state.tau, rstate["tau"], what="limiter memory (not clipped)")
            clipped += int(np.any(np.abs(rtau) > lim))
        assert clipped, "the limit never applied: the test would not see a missing clip"


def test_no_nan_torque_from_degenerate_inputs():
    """Zero Jacobian, zero stiffness, opposite orientation (pi rotation): finite torques."""
    for cfg in (ix.ControllerConfig(n_joints=7), ix.ControllerConfig(n_joints=7, nullspace="exact"),
                ix.ControllerConfig(n_joints=7, nullspace="dynamic")):
        m = ix.Measurement.create(q=np.zeros(7), dq=np.zeros(7), position=[0, 0, 0], orientation=[0, 1, 0, 0],
                                  jacobian=np.zeros((6, 7)), mass_matrix=np.eye(7))
        c = ix.Command.create([0, 0, 0], [1, 0, 0, 0], np.zeros(7), stiffness=0.0, nullspace_stiffness=0.0)
        tau, state, info = STEP(cfg, ix.init(cfg, c), m, c)
        assert np.all(np.isfinite(np.asarray(tau))) and np.all(np.isfinite(np.asarray(info.pose_error)))
        np.testing.assert_allclose(np.linalg.norm(info.pose_error[3:]), np.pi)


# --- bad input ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs,match", [
    (dict(position=[0, 0]), "Command.position"),
    (dict(orientation=[0, 0, 0, 0]), "zero quaternion"),
    (dict(orientation=[1, 0, 0, np.nan]), "Command.orientation contains NaN"),
    (dict(stiffness=[-1, 0, 0, 0, 0, 0]), "Command.stiffness must be >= 0"),
    (dict(damping_factors=-0.5), "Command.damping_factors"),
    (dict(nullspace_stiffness=np.inf), "Command.nullspace_stiffness contains NaN or inf"),
    (dict(wrench=[0] * 5), "Command.wrench"),
    (dict(damping=[1, 1, 1, 1, 1, -1]), "Command.damping must be >= 0"),
])
def test_bad_command_raises(kwargs, match):
    args = dict(position=[0, 0, 0.5], orientation=[1, 0, 0, 0], nullspace_q=np.zeros(7))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ix.Command.create(**args)


def test_bad_measurement_and_config_raise():
    good = dict(q=np.zeros(7), dq=np.zeros(7), position=np.zeros(3), orientation=[1, 0, 0, 0],
                jacobian=np.zeros((6, 7)))
    for field, bad, match in (("q", np.zeros(6), r"Measurement.q: expected shape \(7,\)"), ("jacobian", np.zeros((7, 6)), "jacobian"),
                              ("dq", np.full(7, np.nan), "Measurement.dq contains NaN"),
                              ("orientation", [0, 0, 0, 0], "zero quaternion")):
        with pytest.raises(ValueError, match=match):
            ix.Measurement.create(**{**good, field: bad})
    m = ix.Measurement.create(**good)
    with pytest.raises(ValueError, match=r"expected shape \(6,\) \(n = 6 from ControllerConfig.n_joints\)"):
        ix.validate(ix.ControllerConfig(n_joints=6), measurement=m)
    with pytest.raises(ValueError, match="bias"):
        ix.validate(ix.ControllerConfig(n_joints=7, compensate_bias=True), measurement=m)
    for kw, match in ((dict(filter_pose=0.0), "filter_pose"), (dict(filter_wrench=1.5), "filter_wrench"),
                      (dict(update_frequency=0), "update_frequency"), (dict(update_frequency=-5), "update_frequency"),
                      (dict(nullspace="foo"), "nullspace"), (dict(n_joints=0), "n_joints"),
                      (dict(stiffness_min=10, stiffness_max=5), "stiffness_min"),
                      (dict(wrench_max=(1, 2)), "wrench_max"), (dict(delta_tau_max=-1), "delta_tau_max"),
                      (dict(stiffness_frame="tool"), "stiffness_frame")):
        with pytest.raises(ValueError, match=match):
            ix.ControllerConfig(**{"n_joints": 7, **kw})
    cfg = ix.ControllerConfig(n_joints=7)
    with pytest.raises(ValueError, match="nullspace_q"):
        ix.init(cfg, ix.Command.create([0, 0, 0], [1, 0, 0, 0], np.zeros(6)))


def test_schema_matches_the_pytree_classes():
    """impedax.schema is the one table: each class's fields, in order, are the schema's."""
    import dataclasses

    from impedax import schema
    for cls in (ix.Command, ix.Measurement, ix.ControllerState, ix.StepInfo, ix.FilterParams):
        assert [f.name for f in dataclasses.fields(cls)] == [f.name for f in schema.fields(cls)], cls
        assert set(ix.types.CORE_NDIM.get(cls, schema.core_ndim(cls))) == {f.name for f in schema.fields(cls)}


def test_config_is_hashable_and_static():
    a, b = ix.ControllerConfig(n_joints=7), ix.ControllerConfig(n_joints=7)
    assert hash(a) == hash(b) and a == b
    assert ix.ControllerConfig(n_joints=7, stiffness_max=[1, 2, 3, 4, 5, 6]).stiffness_max == (1, 2, 3, 4, 5, 6)


def test_non_unit_quaternions_are_legal():
    rng = np.random.default_rng(37)
    cfg = ix.ControllerConfig(n_joints=7, filter_pose=1.0)
    meas, cmd = rand_case(rng)
    m, c = to_ix(meas, cmd)
    tau1 = STEP(cfg, ix.init(cfg, c), m, c)[0]
    m2 = m.replace(orientation=-3.0 * m.orientation)
    c2 = c.replace(orientation=0.2 * c.orientation)
    tau2 = STEP(cfg, ix.init(cfg, c2), m2, c2)[0]
    np.testing.assert_allclose(tau1, tau2, rtol=1e-11, atol=1e-11)


def test_exact_cholesky_projector_matches_svd_away_from_singularities():
    """``exact_solver="cholesky"`` (no SVD) gives the SVD projector's torque to ~mu/s_min^2; finite when singular."""
    rng = np.random.default_rng(23)
    for n in (6, 7, 9):
        for _ in range(5):
            J = jnp.asarray(rand_case(rng, n)[0]["jacobian"])
            tau0 = jnp.asarray(rng.normal(size=n) * 10)
            t_svd = np.asarray(PROJECT_EXACT(J, tau0, 1e-6))
            t_chol = np.asarray(PROJECT_EXACT_CHOLESKY(J, tau0, 1e-6))
            np.testing.assert_allclose(t_chol, t_svd, atol=1e-8 * np.linalg.norm(tau0))
            assert np.linalg.norm(np.asarray(J) @ t_chol) < 1e-8 * np.linalg.norm(tau0)
    J = jnp.zeros((6, 7)).at[0, 0].set(1.0)  # rank 1
    t = np.asarray(PROJECT_EXACT_CHOLESKY(J, jnp.ones(7), 1e-6))
    np.testing.assert_allclose(t, [0, 1, 1, 1, 1, 1, 1], atol=1e-9)
    g = jax.jit(jax.grad(lambda j: jnp.sum(ns.project_exact_cholesky(j, jnp.ones(7), 1e-6) ** 2)))(J)
    assert np.all(np.isfinite(np.asarray(g)))
    # through the controller: same torque as the SVD solver
    meas, cmd = rand_case(rng)
    m, c = to_ix(meas, cmd)
    cfg = ix.ControllerConfig(n_joints=7, nullspace="exact")
    t1 = STEP(cfg, ix.init(cfg, c), m, c)[0]
    cfg2 = cfg.replace(exact_solver="cholesky")
    t2 = STEP(cfg2, ix.init(cfg2, c), m, c)[0]
    np.testing.assert_allclose(np.asarray(t2), np.asarray(t1), atol=1e-7 * float(np.max(np.abs(np.asarray(t1)))))
    with pytest.raises(ValueError, match="exact_solver"):
        ix.ControllerConfig(n_joints=7, exact_solver="qr")
