"""The numbers and claims of docs/GUIDE.md, each checked cheaply (the long runs: docs/guide_numbers.py, whose
output docs/guide_numbers.txt is committed)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import impedax as ix

jax.config.update("jax_enable_x64", True)


@pytest.mark.parametrize("p,seconds", [(0.1, 9.49), (0.999, 0.1448)])
def test_filter_time_constants(p, seconds):
    """GUIDE "Units and frames": p = 0.1 is a ~9.5 s time constant, p = 0.999 ~0.145 s (kappa = -1 / ln(1 - p)),
    and the filter at 1 kHz reaches 1 - 1/e of a step change after kappa seconds."""
    kappa = -1.0 / np.log(1.0 - p)
    assert abs(kappa - seconds) < 5e-3 * seconds
    a = ix.filters.filter_coefficient(p, 1000.0)
    steps = int(round(kappa * 1000.0))
    reached = 1.0 - (1.0 - a) ** steps
    assert abs(reached - (1.0 - np.exp(-1.0))) < 2e-3


@pytest.mark.parametrize("name,trans,rot,zeta_t,zeta_r", [
    ("panda", (4.4, 11.7), (0.10, 0.31), (0.29, 0.48), (1.8, 3.2)),
    ("iiwa14", (6.9, 15.8), (0.10, 0.39), (0.25, 0.38), (1.6, 3.2)),
])
def test_cartesian_inertia_at_home(name, trans, rot, zeta_t, zeta_r):
    """GUIDE "Damping design": diagonal of Lambda = (J M^-1 J^T)^-1 at the home keyframe and the effective damping
    ratio 1 / sqrt(Lambda_ii) of the unit-mass rule (ranges as printed, rounded)."""
    from impedax import robots
    from impedax.measure import measure_mujoco

    robot = robots.load(name)
    d = robot.make_data()
    mujoco.mj_forward(robot.model, d)
    m = measure_mujoco(robot.model, d, robot.arms[0])
    J, M = np.asarray(m.jacobian, float), np.asarray(m.mass_matrix, float)
    lam = np.diag(np.linalg.inv(J @ np.linalg.solve(M, J.T)))
    r = lambda x: (round(x.min(), 2), round(x.max(), 2))  # noqa: E731
    assert r(lam[:3]) == pytest.approx(trans, abs=0.051)
    assert r(lam[3:]) == pytest.approx(rot, abs=0.0051)
    assert r(1 / np.sqrt(lam[:3])) == pytest.approx(zeta_t, abs=0.0051)
    assert r(1 / np.sqrt(lam[3:])) == pytest.approx(zeta_r, abs=0.051)


def test_closed_loop_nullspace_drift_exact_below_1mm_damped_larger():
    """GUIDE "Nullspace drift": with k_ns = 10 Nm/rad the damped projector leaves a steady-state pose error of
    millimetres, the exact one below 1 mm (Panda, random reach targets, MuJoCo C backend, 2 envs x 2 s)."""
    from impedax import robots, sim

    robot = robots.load("panda")
    err = {}
    for mode in ("damped", "exact"):
        env = sim.Env(robot, sim.Env.default_config(robot.n_joints, nullspace=mode), task=sim.Reach(), backend="mujoco")
        out = sim.evaluate(env, n_envs=2, n_steps=2000)["per_env"]
        err[mode] = (np.asarray(out["final_position_error"]), np.asarray(out["final_orientation_error"]))
    assert err["exact"][0].max() < 1e-3, err
    assert err["damped"][0].mean() > 3e-3 and err["damped"][0].mean() > 10 * err["exact"][0].mean(), err
    assert err["damped"][1].mean() > 5 * err["exact"][1].mean(), err


def test_min_jerk_is_the_quintic():
    """impedax.sim.tasks min_jerk: 10 s^3 - 15 s^4 + 6 s^5 (the minimum-jerk blend), clipped to [0, 1], with zero
    velocity and acceleration at both ends (derivatives by autodiff against the polynomial's)."""
    from impedax.sim.tasks import min_jerk

    s = np.linspace(-0.2, 1.2, 141)
    c = np.clip(s, 0, 1)
    np.testing.assert_allclose(np.asarray(min_jerk(jnp.asarray(s))), 10 * c**3 - 15 * c**4 + 6 * c**5, atol=1e-14)
    d1 = jax.jit(jax.vmap(jax.grad(min_jerk)))
    d2 = jax.jit(jax.vmap(jax.grad(jax.grad(min_jerk))))
    inner = jnp.linspace(0.01, 0.99, 50)
    x = np.asarray(inner)
    np.testing.assert_allclose(np.asarray(d1(inner)), 30 * x**2 - 60 * x**3 + 30 * x**4, atol=1e-12)
    np.testing.assert_allclose(np.asarray(d2(inner)), 60 * x - 180 * x**2 + 120 * x**3, atol=1e-10)
    ends = jnp.asarray([0.0, 1.0])
    np.testing.assert_allclose(np.asarray(min_jerk(ends)), [0.0, 1.0])
    np.testing.assert_allclose(np.asarray(d1(ends)), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(d2(jnp.asarray([1e-9, 1 - 1e-9]))), 0.0, atol=1e-6)
