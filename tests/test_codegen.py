"""impedax.codegen: the XLA CPU options impedax compiles its own programs with, and that they reach them."""

import jax
import numpy as np
import pytest

from impedax import codegen
from impedax.sim import Env, Hold, rollout

@pytest.fixture(scope="module")
def panda():
    from impedax.robots import load

    return load("panda")


BOGUS = {"xla_cpu_impedax_no_such_option": True}  # XLA refuses it by name when a program is compiled with it


def test_options_for_the_cpu_and_when_the_user_decides(monkeypatch):
    monkeypatch.delenv(codegen.ENV_VAR, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    assert codegen.options("cpu") == codegen.CPU_OPTIONS
    assert codegen.options("gpu") is None and codegen.options("tpu") is None
    monkeypatch.setenv(codegen.ENV_VAR, "1")  # XLA's defaults everywhere
    assert codegen.options("cpu") is None
    monkeypatch.delenv(codegen.ENV_VAR)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")  # the user's own choice wins
    assert codegen.options("cpu") is None


def test_options_compile_and_give_the_same_values(monkeypatch):
    """The options are known to this jaxlib, and a small controller-like program gives XLA's default's values."""
    import jax.numpy as jnp

    monkeypatch.delenv(codegen.ENV_VAR, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "")
    assert codegen._supported()

    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=(7, 7)) / 7.0, jnp.float32)
    x = jnp.asarray(rng.normal(size=(6, 7)), jnp.float32)

    def f(x):  # a contraction: roundoff does not grow along the loop
        return jax.lax.scan(lambda c, _: (0.5 * jnp.tanh(c @ w) + 0.1 * x, jnp.sum(c * c)), x, None, length=20)

    a = jax.jit(f, compiler_options={"xla_cpu_use_fusion_emitters": True})(x)
    b = codegen.jit(f)(x)
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(v), np.asarray(u), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("backend", ["mujoco", "mujoco-state", "mjx"])
def test_the_backends_compile_with_the_options(monkeypatch, panda, backend):
    """A rollout's programs (the C loop's control program, its threaded loop's one program per period, the MJX
    rollout) are compiled with ``options()``: with an option XLA does not know, compiling fails naming it."""
    from impedax.sim.c_backend import CBackend

    env = Env(panda, task=Hold(), backend=backend.split("-")[0])
    if backend == "mujoco-state":
        env.engine = CBackend(env.layout, gather="state", threads=1)
    state = env.reset(jax.random.PRNGKey(0), 2)
    monkeypatch.setattr(codegen, "options", lambda platform=None: dict(BOGUS))
    with pytest.raises(Exception, match="xla_cpu_impedax_no_such_option"):
        rollout(env, state, n_steps=2)


def test_the_tuning_objective_compiles_with_the_options(monkeypatch):
    """``tuning.Objective``'s programs (value, gradients, populations) go through ``options()`` too."""
    import jax.numpy as jnp

    from impedax import tuning

    class Quadratic(tuning.Objective):  # the real compiled-call plumbing, no simulation
        def __init__(self):
            self.space, self.n_steps, self.truncate = tuning.Space(jnp.zeros(2), tuning.Free()), 1, None
            self.env = type("E", (), {"engine": type("G", (), {"traceable": True})(), "impl": "jax",
                                      "model": type("M", (), {"opt": type("O", (), {"iterations": 1})()})()})()
            self.compile_s, self._compiled = {}, {}

        def rollout_loss(self, theta, state):
            return jnp.sum((self.space.ravel(theta) - state) ** 2), {}

    state = jnp.ones(2)
    assert float(Quadratic().value(jnp.zeros(2), state)[0]) == 2.0
    monkeypatch.setattr(codegen, "options", lambda platform=None: dict(BOGUS))
    for call in (lambda o: o.value(jnp.zeros(2), state), lambda o: o.value_and_grad(jnp.zeros(2), state),
                 lambda o: o.population(jnp.zeros((3, 2)), state)):
        with pytest.raises(Exception, match="xla_cpu_impedax_no_such_option"):
            call(Quadratic())
