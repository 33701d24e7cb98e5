"""Remat (``jax.checkpoint``) settings of a differentiable rollout: what the reverse pass stores per step.

``checkpoint`` of :func:`impedax.sim.rollout` (and of the tuning objective) is one of:

- ``False``: nothing rematerialised: every step's residuals are stored (memory grows with the horizon);
- ``True`` or ``"step"``: each control step rematerialised, only the carried state stored (bounded memory,
  the forward step recomputed in the reverse pass);
- ``"dots"``: per step, keeping the results of matrix products (``jax.checkpoint_policies.dots_saveable``);
- ``"solver"``: per step, keeping the constraint solver's outputs (tagged ``"mjx_solver"`` by the MJX
  backend), so the recomputation skips the solve where its derivative is not needed
  (``MJXBackend.solver_grad = "straight_through"``);
- ``"every:K"``: blocks of K steps rematerialised as a whole (only every K-th state stored; n_steps must be
  a multiple of K).
"""

from __future__ import annotations

from typing import Optional, Tuple, Union

import jax

Spec = Union[bool, str, None]


def parse(spec: Spec) -> Tuple[bool, Optional[object], int]:
    """``(per_step, policy, every)``: remat each step (with ``policy``), or blocks of ``every`` steps."""
    if spec is None or spec is False:
        return False, None, 1
    if spec is True or spec == "step":
        return True, None, 1
    if spec == "dots":
        return True, jax.checkpoint_policies.dots_saveable, 1
    if spec == "solver":
        return True, jax.checkpoint_policies.save_only_these_names("mjx_solver"), 1
    if isinstance(spec, str) and spec.startswith("every:"):
        k = int(spec.split(":", 1)[1])
        if k < 1:
            raise ValueError(f"checkpoint={spec!r}: K must be >= 1")
        return False, None, k
    raise ValueError(f"checkpoint must be False, True, 'step', 'dots', 'solver' or 'every:K', got {spec!r}")
