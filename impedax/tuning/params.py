"""Tunable parameters: a user pytree, a transform per leaf, and a flat vector view for black-box optimisers.

Gradient descent runs on an unconstrained pytree ``theta``; the controller sees ``space.constrain(theta)``.
Each leaf of the user's parameter pytree (e.g. :class:`impedax.sim.Gains`, a gain schedule ``(times,
gains)``, MLP weights) gets a transform:

- :class:`LogScale` ``(lo, hi)``, ``0 < lo < hi``: ``x = exp(log lo + (log hi - log lo) sigmoid(theta))``;
  scale-free steps for stiffnesses spanning decades.
- :class:`Softplus` ``(lo=0, hi=None)``: ``x = lo + softplus(theta)``, or with ``hi`` the bounded
  ``lo + (hi - lo) sigmoid(theta)``; reaches ``lo`` (e.g. zero stiffness) only in the limit, with a finite
  derivative everywhere.
- :class:`Bounded` ``(lo, hi)``: ``lo + (hi - lo) sigmoid(theta)`` (e.g. filter parameters in (0, 1]).
- :class:`Free`: identity (MLP weights, feed-forward wrenches).
- :class:`Fixed`: not tuned; the leaf keeps its initial value (e.g. a schedule's knot times).

The transforms of one :class:`Space` form a pytree *prefix* of the parameters: one transform may cover a
whole subtree (``Free()`` for all weights of an MLP).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

Array = Any

#: How far inside the open bounds :meth:`Transform.inverse` clips a value that sits on a bound (relative).
EDGE = 1e-6


class Transform:
    """A map from an unconstrained real ``theta`` to a parameter value ``x`` (elementwise)."""

    tuned = True
    #: ``forward`` is a function of ``sigmoid(theta)`` (a two-sided bound): see :meth:`Space.box_mask`
    sigmoid_box = False

    def forward(self, theta):
        raise NotImplementedError

    def inverse(self, x):
        raise NotImplementedError

    def bounds(self):
        """(lo, hi) of ``x`` (``-inf``/``inf`` when open)."""
        return -math.inf, math.inf

    def element_bounds(self, n: int):
        """Bounds of each of the ``n`` elements of a leaf: two (n,) arrays."""
        lo, hi = self.bounds()
        return np.full(n, lo, float), np.full(n, hi, float)

    def element_sigmoid_box(self, n: int):
        """(n,) bools: which elements of a leaf are :attr:`sigmoid_box` elements."""
        return np.full(n, bool(self.sigmoid_box))


def _logit(u):
    return jnp.log(u) - jnp.log1p(-u)


def _check(lo, hi, name, positive=False):
    lo, hi = float(lo), (math.inf if hi is None else float(hi))
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise ValueError(f"{name}: need lo < hi, got ({lo}, {hi})")
    if positive and lo <= 0:
        raise ValueError(f"{name}: lo must be > 0 (use Softplus for a zero lower bound), got {lo}")
    return lo, hi


@dataclasses.dataclass(frozen=True)
class LogScale(Transform):
    """``x`` in ``(lo, hi)``, uniform in ``log x`` over the real line of ``theta``; ``0 < lo < hi < inf``."""

    lo: float
    hi: float
    sigmoid_box = True

    def __post_init__(self):
        lo, hi = _check(self.lo, self.hi, "LogScale", positive=True)
        if math.isinf(hi):
            raise ValueError("LogScale: hi must be finite (use Softplus for an open upper bound)")

    def forward(self, theta):
        a, b = math.log(self.lo), math.log(self.hi)
        return jnp.exp(a + (b - a) * jax.nn.sigmoid(theta))

    def inverse(self, x):
        a, b = math.log(self.lo), math.log(self.hi)
        u = (jnp.log(jnp.asarray(x, float)) - a) / (b - a)
        return _logit(jnp.clip(u, EDGE, 1.0 - EDGE))

    def bounds(self):
        return self.lo, self.hi


@dataclasses.dataclass(frozen=True)
class Bounded(Transform):
    """``x = lo + (hi - lo) sigmoid(theta)`` in ``(lo, hi)``."""

    lo: float
    hi: float
    sigmoid_box = True

    def __post_init__(self):
        if math.isinf(_check(self.lo, self.hi, "Bounded")[1]) or math.isinf(self.lo):
            raise ValueError("Bounded: both bounds must be finite")

    def forward(self, theta):
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(theta)

    def inverse(self, x):
        u = (jnp.asarray(x, float) - self.lo) / (self.hi - self.lo)
        return _logit(jnp.clip(u, EDGE, 1.0 - EDGE))

    def bounds(self):
        return self.lo, self.hi


@dataclasses.dataclass(frozen=True)
class Softplus(Transform):
    """``x = lo + softplus(theta)`` (``hi`` None) or ``lo + (hi - lo) sigmoid(theta)``: values down to ``lo``
    (zero stiffness with ``lo=0``) with finite derivatives."""

    lo: float = 0.0
    hi: Any = None
    #: a value at ``lo`` is inverted to ``lo + floor`` (softplus^-1 of 0 is -inf) [units of x]
    floor: float = 1e-6

    def __post_init__(self):
        _check(self.lo, self.hi, "Softplus")

    @property
    def sigmoid_box(self):
        return self.hi is not None

    def forward(self, theta):
        if self.hi is None:
            return self.lo + jax.nn.softplus(theta)
        return self.lo + (self.hi - self.lo) * jax.nn.sigmoid(theta)

    def inverse(self, x):
        x = jnp.asarray(x, float)
        if self.hi is None:
            y = jnp.maximum(x - self.lo, self.floor)
            return y + jnp.log(-jnp.expm1(-y))  # softplus^-1, stable for large y
        u = (x - self.lo) / (self.hi - self.lo)
        return _logit(jnp.clip(u, max(EDGE, self.floor / (self.hi - self.lo)), 1.0 - EDGE))

    def bounds(self):
        return self.lo, (math.inf if self.hi is None else float(self.hi))


@dataclasses.dataclass(frozen=True)
class Free(Transform):
    """Identity: an unbounded parameter."""

    def forward(self, theta):
        return theta

    def inverse(self, x):
        return jnp.asarray(x)


@dataclasses.dataclass(frozen=True)
class Fixed(Transform):
    """Not tuned: the leaf keeps its initial value."""

    tuned = False

    def forward(self, theta):
        return theta

    def inverse(self, x):
        return jnp.asarray(x)


def _is_transform(x):
    return isinstance(x, Transform)


class Space:
    """The tunable parameter space: an initial parameter pytree and a pytree (prefix) of transforms.

    Args:
      initial: the user's parameter pytree (physical values), e.g. ``Gains.default()``.
      transforms: a pytree prefix of ``initial`` with a :class:`Transform` at every leaf (a transform at an
        inner node applies to every leaf below it).

    ``theta`` (the unconstrained pytree the optimiser sees) holds only the *tuned* leaves; fixed leaves stay
    at their initial value. :meth:`ravel` / :meth:`unravel` give a flat float vector of ``theta`` for
    black-box optimisers (CMA-ES, Bayesian optimisation).
    """

    def __init__(self, initial, transforms):
        self.initial = jax.tree_util.tree_map(jnp.asarray, initial)
        try:
            expanded = jax.tree_util.tree_map(
                lambda t, sub: jax.tree_util.tree_map(lambda _: t, sub), transforms, self.initial,
                is_leaf=_is_transform)
        except ValueError as e:
            raise ValueError(f"Space: transforms must be a pytree prefix of the parameters: {e}") from e
        leaves_t = jax.tree_util.tree_leaves(expanded, is_leaf=_is_transform)
        leaves_x, self._treedef = jax.tree_util.tree_flatten(self.initial)
        if len(leaves_t) != len(leaves_x) or not all(_is_transform(t) for t in leaves_t):
            raise ValueError("Space: every parameter leaf needs a Transform")
        self._transforms = leaves_t
        self._tuned = [i for i, t in enumerate(leaves_t) if t.tuned]
        for i in self._tuned:
            x = np.asarray(leaves_x[i], float)
            lo, hi = leaves_t[i].element_bounds(x.size)
            lo, hi = lo.reshape(x.shape), hi.reshape(x.shape)
            if np.any(~np.isfinite(x)):
                raise ValueError(f"Space: initial parameter leaf {i} is not finite")
            if np.any(x < lo) or np.any(x > hi):
                raise ValueError(f"Space: initial parameter leaf {i} = {x} outside the bounds ({lo}, {hi}) of "
                                 f"{leaves_t[i]}")
        self._leaves_x = leaves_x
        theta0 = self.unconstrain(self.initial)
        flat, self._unravel = ravel_pytree(theta0)
        self.size = int(flat.size)

    # ------------------------------------------------------------------------------------ pytree views

    def unconstrain(self, params):
        """``theta`` (a list of the tuned leaves, unconstrained) of a physical parameter pytree."""
        leaves = self._treedef.flatten_up_to(params)
        return [jnp.asarray(self._transforms[i].inverse(leaves[i]), jnp.result_type(float)) for i in self._tuned]

    def constrain(self, theta):
        """The physical parameter pytree of ``theta`` (differentiable)."""
        leaves = list(self._leaves_x)
        for j, i in enumerate(self._tuned):
            leaves[i] = self._transforms[i].forward(theta[j])
        return jax.tree_util.tree_unflatten(self._treedef, leaves)

    def init(self):
        """``theta`` of the initial parameters."""
        return self.unconstrain(self.initial)

    @property
    def transforms(self):
        """The transforms as a pytree of the parameters' structure (one :class:`Transform` per leaf)."""
        return jax.tree_util.tree_unflatten(self._treedef, self._transforms)

    def with_initial(self, initial) -> "Space":
        """The same space (transforms, bounds, fixed leaves) started at ``initial``: e.g. warm-starting a
        tuning run from a previous run's answer. ``ValueError`` if ``initial`` has another structure or a
        tuned leaf outside its bounds."""
        try:
            self._treedef.flatten_up_to(initial)
        except (ValueError, TypeError) as e:
            raise ValueError(f"with_initial: the parameters' structure differs from the space's: {e}") from e
        return Space(initial, self.transforms)

    # ------------------------------------------------------------------------------------ flat views

    def ravel(self, theta) -> Array:
        """Flat (size,) vector of ``theta``."""
        return ravel_pytree(theta)[0]

    def unravel(self, vec):
        """``theta`` from a flat (size,) vector (traceable; vmap it for a population)."""
        return self._unravel(vec)

    def box_mask(self) -> np.ndarray:
        """(size,) bools over the flat vector: True where the element's transform is a function of
        ``sigmoid(theta)`` (two-sided bounds: :class:`LogScale`, :class:`Bounded`, :class:`Softplus` with
        ``hi``), which a bound reaches only as ``theta -> +-inf`` (``methods.gradient(projected=True)``)."""
        return np.concatenate([self._transforms[i].element_sigmoid_box(int(np.size(self._leaves_x[i])))
                               for i in self._tuned])

    def bounds(self):
        """Per-element bounds of the physical parameters of the tuned leaves (flat, ``(lo, hi)`` arrays)."""
        pairs = [self._transforms[i].element_bounds(int(np.size(self._leaves_x[i]))) for i in self._tuned]
        return np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])


# ------------------------------------------------------------------------------------------ gains helpers


def gains_space(initial=None, translational=(10.0, 5000.0), rotational=(1.0, 500.0), damping_factor=(0.05, 4.0),
                nullspace=(0.0, 100.0), damping=(0.1, 500.0), zero_stiffness_axes=()) -> Space:
    """A :class:`Space` over :class:`impedax.sim.Gains` with the usual bounds.

    Args:
      initial: starting gains (default ``Gains.default()``).
      translational, rotational: stiffness bounds [N/m], [Nm/rad] (log-scaled).
      damping_factor: bounds of the damping ratios (log-scaled).
      nullspace: bounds of the nullspace stiffness [Nm/rad] (``Softplus``: 0 allowed).
      damping: bounds of explicit damping [Ns/m, Nms/rad], used when ``initial.damping`` is set.
      zero_stiffness_axes: stiffness indices (0..5) whose lower bound is 0 (``Softplus``), e.g. (2,) for
        force control along z. Then all six stiffnesses use ``Softplus(0, hi)``.
    """
    from impedax.sim.policies import Gains

    g = Gains.default() if initial is None else initial
    if zero_stiffness_axes:
        k_t = Softplus(0.0, max(translational[1], rotational[1]))
    else:
        k_t = _PerElement([LogScale(*translational)] * 3 + [LogScale(*rotational)] * 3)
    return Space(g, Gains(
        stiffness=k_t,
        damping_factors=LogScale(*damping_factor),
        nullspace_stiffness=Softplus(nullspace[0], nullspace[1]),
        nullspace_damping_factor=LogScale(*damping_factor),
        damping=None if g.damping is None else Softplus(0.0, damping[1]),
    ))


@dataclasses.dataclass(frozen=True)
class _PerElement(Transform):
    """One transform per element of the last axis of a leaf (e.g. translational vs rotational stiffness; a
    (K, 6) schedule leaf gets the same six transforms at every knot)."""

    parts: tuple

    def __init__(self, parts):
        object.__setattr__(self, "parts", tuple(parts))

    def forward(self, theta):
        return jnp.stack([t.forward(theta[..., i]) for i, t in enumerate(self.parts)], -1)

    def inverse(self, x):
        x = jnp.asarray(x, float)
        return jnp.stack([t.inverse(x[..., i]) for i, t in enumerate(self.parts)], -1)

    def _tile(self, n: int, values):
        """One value per part, tiled over a leaf of ``n`` elements."""
        m = len(self.parts)
        if n % m:
            raise ValueError(f"per_element: {m} transforms for a leaf of {n} elements")
        return np.tile(np.asarray(values), n // m)

    def element_bounds(self, n: int):
        b = [t.bounds() for t in self.parts]
        return self._tile(n, [float(x[0]) for x in b]), self._tile(n, [float(x[1]) for x in b])

    def element_sigmoid_box(self, n: int):
        return self._tile(n, [bool(t.sigmoid_box) for t in self.parts])


def per_element(parts) -> Transform:
    """A transform of a 1-D leaf given one :class:`Transform` per element."""
    return _PerElement(parts)


def schedule_space(base: Space, n_knots: int = 16, duration: float = 1.0) -> Space:
    """A :class:`Space` over a :class:`impedax.sim.policies.GainSchedule` of ``n_knots`` knots over
    ``duration`` [s], every knot starting at ``base.initial`` (a :class:`Gains`) with ``base``'s transforms
    and bounds (e.g. :func:`gains_space`): ``n_knots`` x ``base.size`` parameters; the duration is fixed."""
    from impedax.sim.policies import GainSchedule

    return Space(GainSchedule.constant(base.initial, n_knots, duration), GainSchedule(base.transforms, Fixed()))


def residual_mlp_space(base: Space, key=None, hidden=(32, 32), max_log_scale: float = 1.0) -> Space:
    """A :class:`Space` over a :class:`impedax.sim.policies.ResidualMLP` on ``base`` (e.g. :func:`gains_space`):
    the base gains tuned in ``base``'s bounds, the MLP's weights free (its output layer starts at zero, so the
    policy starts at ``base.initial`` exactly), the scale range ``max_log_scale`` fixed. ``key``: the hidden
    layers' initialisation (default ``PRNGKey(0)``)."""
    from impedax.sim.policies import ResidualMLP, init_residual_mlp

    key = jax.random.PRNGKey(0) if key is None else key
    init = init_residual_mlp(key, base.initial, hidden=hidden, max_log_scale=max_log_scale)
    return Space(init, ResidualMLP(base.transforms, Free(), Fixed()))


#: The parameterisations of :func:`policy_space`, by name.
POLICY_SPACES = ("gains", "schedule", "residual_mlp")


def policy_space(kind: str, base: Space, duration: float = 1.0, n_knots: int = 16, key=None):
    """``(space, policy)`` of a parameterisation of the impedance over ``base`` (a :class:`Space` over constant
    :class:`impedax.sim.Gains`, e.g. :func:`gains_space`), for :class:`impedax.tuning.Objective` and the saved
    file's policy:

    - ``"gains"``: ``base`` itself, :func:`impedax.sim.impedance_policy` (14 parameters for the default gains);
    - ``"schedule"``: :func:`schedule_space` of ``n_knots`` knots over ``duration`` [s] (the rollout's length),
      :func:`impedax.sim.policies.schedule_policy`;
    - ``"residual_mlp"``: :func:`residual_mlp_space` (``key``: its initialisation),
      :func:`impedax.sim.policies.residual_mlp_impedance`.
    """
    from impedax.sim import policies

    if kind == "gains":
        return base, policies.impedance_policy
    if kind == "schedule":
        return schedule_space(base, n_knots, duration), policies.schedule_policy
    if kind == "residual_mlp":
        return residual_mlp_space(base, key), policies.residual_mlp_impedance
    raise ValueError(f"policy_space: unknown parameterisation {kind!r}; one of {POLICY_SPACES}")
