"""Tuned parameters on disk (JSON) and back into :class:`Gains`, :class:`impedax.Command` and
:class:`impedax.ControllerConfig`.

File format (``"format": "impedax.tuned/1"``)::

    {"format": "impedax.tuned/1",
     "policy": "impedance",              # optional: which policy runs these params (see POLICIES); default
                                         # from the params' type (Gains: impedance, GainSchedule: schedule,
                                         # ForceGains: force_feedback; MLP weights need "mlp")
     "params": <tagged pytree>,          # e.g. {"type": "Gains", "stiffness": [...6], "damping_factors": [...6],
                                         #       "nullspace_stiffness": 10.0, "nullspace_damping_factor": 1.0,
                                         #       "damping": null}
     "meta": {...}}                      # free-form (loss, task, ...)

Tagged pytrees: ``Gains``, ``GainSchedule``, ``ForceGains``, ``FilterParams``, ``WithFilters`` and ``Command``
(by field), lists/tuples
(``{"type": "tuple", "items": [...]}``), dicts, arrays (nested lists) and numbers.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Optional, Union

import jax.numpy as jnp
import numpy as np

import impedax as ix
from impedax.filters import FilterParams
from impedax.sim import policies as _pol
from impedax.sim.policies import ForceGains, Gains, GainSchedule, ResidualMLP
from impedax.tuning.objective import WithFilters

FORMAT = "impedax.tuned/1"
_TYPES = {"Gains": Gains, "GainSchedule": GainSchedule, "ForceGains": ForceGains, "FilterParams": FilterParams,
          "WithFilters": WithFilters, "Command": ix.Command, "ResidualMLP": ResidualMLP}

#: Policies a gains file can name: ``(observation, params, key) -> Command``.
POLICIES = {"impedance": _pol.impedance_policy, "schedule": _pol.schedule_policy,
            "mlp": _pol.mlp_variable_impedance, "residual_mlp": _pol.residual_mlp_impedance,
            "force_feedback": _pol.force_feedback_policy, "tracking": _pol.tracking_policy}


def default_policy_name(params) -> Optional[str]:
    """The policy of a parameter pytree by its type (``None``: the type does not say, e.g. MLP weights)."""
    p = params.policy if isinstance(params, WithFilters) else params
    return {Gains: "impedance", GainSchedule: "schedule", ForceGains: "force_feedback",
            ResidualMLP: "residual_mlp"}.get(type(p))


def params_to_json(p) -> Any:
    """A JSON-serialisable tagged form of a parameter pytree."""
    if p is None:
        return None
    for name, cls in _TYPES.items():
        if type(p) is cls:
            return dict(type=name, **{f.name: params_to_json(getattr(p, f.name)) for f in dataclasses.fields(p)})
    if isinstance(p, (tuple, list)):
        return dict(type="tuple" if isinstance(p, tuple) else "list", items=[params_to_json(x) for x in p])
    if isinstance(p, dict):
        return dict(type="dict", items={str(k): params_to_json(v) for k, v in p.items()})
    a = np.asarray(p)
    if a.dtype.kind not in "fiub":
        raise ValueError(f"cannot serialise a parameter of type {type(p).__name__}")
    return a.astype(float).tolist() if a.ndim else float(a)


def params_from_json(d) -> Any:
    """Inverse of :func:`params_to_json` (arrays come back as ``jnp`` arrays of the default float dtype)."""
    if d is None:
        return None
    if isinstance(d, dict):
        t = d.get("type")
        if t in _TYPES:
            cls = _TYPES[t]
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = set(d) - names - {"type"}
            if unknown:
                raise ValueError(f"{t}: unknown fields {sorted(unknown)}")
            return cls(**{k: params_from_json(d.get(k)) for k in names})
        if t in ("tuple", "list"):
            items = [params_from_json(x) for x in d["items"]]
            return tuple(items) if t == "tuple" else items
        if t == "dict":
            return {k: params_from_json(v) for k, v in d["items"].items()}
        raise ValueError(f"unknown parameter type {t!r}")
    return jnp.asarray(d, jnp.result_type(float))


def save_gains(path: Union[str, Path], params, meta: Optional[dict] = None, policy: Optional[str] = None) -> Path:
    """Write tuned parameters (``Gains``, ``WithFilters``, a ``GainSchedule``, MLP weights, ...) to ``path``
    (JSON). ``policy``: the name (:data:`POLICIES`) of the policy that runs them (default from the type)."""
    policy = policy or default_policy_name(params)
    if policy is not None and policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; known: {sorted(POLICIES)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = dict(format=FORMAT, params=params_to_json(params), meta=_jsonable(meta or {}))
    if policy is not None:
        doc["policy"] = policy
    path.write_text(json.dumps(doc, indent=1))
    return path


def load_gains(path: Union[str, Path], with_meta: bool = False):
    """Read parameters written by :func:`save_gains` (``(params, meta)`` with ``with_meta``)."""
    doc = json.loads(Path(path).read_text())
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: not an impedax tuned-parameter file (format {doc.get('format')!r})")
    p = params_from_json(doc["params"])
    return (p, doc.get("meta", {})) if with_meta else p


def load_policy(path: Union[str, Path]):
    """``(policy_fn, params, meta)`` of a gains file: the policy it names (or its params' type implies) and
    its parameters, ready for :func:`impedax.sim.rollout` / :func:`impedax.sim.evaluate` (``WithFilters``:
    the policy part; apply the filters with :func:`apply_to_config`)."""
    doc = json.loads(Path(path).read_text())
    params, meta = load_gains(path, with_meta=True)
    name = doc.get("policy") or default_policy_name(params)
    if name is None:
        raise ValueError(f"{path}: the file does not name its policy (save it with policy=...)")
    if name not in POLICIES:
        raise ValueError(f"{path}: unknown policy {name!r}; known: {sorted(POLICIES)}")
    return POLICIES[name], (params.policy if isinstance(params, WithFilters) else params), meta


def apply_to_command(command: ix.Command, params) -> ix.Command:
    """``command`` with the gains of ``params`` (a :class:`Gains` or :class:`WithFilters` of one) broadcast
    onto its batch shape; explicit damping is set when the gains have it."""
    g = params.policy if isinstance(params, WithFilters) else params
    if not isinstance(g, Gains):
        raise ValueError(f"apply_to_command needs Gains, got {type(g).__name__}")
    batch = jnp.shape(command.position)[:-1]
    b = lambda x, s: jnp.broadcast_to(jnp.asarray(x, command.position.dtype), batch + s)  # noqa: E731
    return command.replace(stiffness=b(g.stiffness, (6,)), damping_factors=b(g.damping_factors, (6,)),
                           nullspace_stiffness=b(g.nullspace_stiffness, ()),
                           nullspace_damping_factor=b(g.nullspace_damping_factor, ()),
                           damping=None if g.damping is None else b(g.damping, (6,)))


def apply_to_config(config: ix.ControllerConfig, params) -> ix.ControllerConfig:
    """``config`` with the tuned filter parameters of ``params`` (a :class:`WithFilters` or
    :class:`FilterParams`); unchanged for plain gains."""
    f = params.filters if isinstance(params, WithFilters) else params
    if not isinstance(f, FilterParams):
        return config
    v = lambda x: min(1.0, float(np.asarray(x)))  # noqa: E731
    return config.replace(filter_nullspace=v(f.nullspace), filter_stiffness=v(f.stiffness), filter_pose=v(f.pose),
                          filter_wrench=v(f.wrench))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    a = np.asarray(x)
    return a.tolist() if a.ndim else a.item()
