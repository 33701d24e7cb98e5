"""One driver for every tuning method: budget in env-steps, time limit, early stopping on a validation
batch, a history with the env-steps and wall-clock of every iteration, and the outputs.

>>> from impedax import tuning
>>> prob = tuning.Problem(objective, batch_size=32)                      # fresh randomized envs per iteration
>>> val = objective.env.reset(jax.random.PRNGKey(123), 256)                # the validation batch
>>> res = tuning.run(tuning.methods.gradient(optax.adam(0.2)), prob, budget_env_steps=1e6, validation=val)
>>> res = tuning.run(tuning.blackbox.cmaes(16), prob, budget_env_steps=1e7, validation=val)

Wall-clock: every iteration is timed with ``perf_counter`` around ``update`` (results blocked on), minus the
compile time the objective spent inside it (:attr:`Objective.compile_s`); validation rollouts are timed
apart (``eval_s``) and not charged to the method. Env-steps count the method's training rollouts only.
``warmup=True`` runs one update first and throws it away (its own key: the run itself is unchanged), so
that one-time costs that are not the objective's compile (the method's own jitted steps, the first draw of
envs at a new batch size, the first execution of each program) are timed apart too (``warmup_s``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, List, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from impedax.tuning.methods import Method
from impedax.tuning.problem import Problem


@dataclasses.dataclass
class RunResult:
    """What :func:`run` returns.

    Attributes:
      method: the method's name.
      x: the best flat parameter vector (lowest validation loss seen; without validation: the method's last
        answer); params: ``space.constrain`` of it (e.g. a :class:`Gains`).
      best_val: its validation loss (``nan`` without validation).
      final_x: (K, d) the method's last answers (K learners for ``many``), final_val: (K,) their validation
        losses.
      history: one dict per iteration: ``iteration``, ``loss`` (training batch), ``env_steps`` and ``wall_s``
        (cumulative), ``dt_s`` (this iteration), ``val`` (list of K validation losses, when evaluated),
        ``best_val``, ``val_env_steps`` (cumulative env-steps of the validations so far: K candidates x the
        validation batch x its horizon each time), and the method's own ``info``.
      snapshots: ``(env_steps, wall_s, x, val)`` whenever the best validation loss improved (the best-so-far
        answer at any budget: for comparisons at equal env-steps or equal wall-clock).
      stopped: "iterations", "budget", "time", "early_stop" or "non_finite".
      compile_s: compile time spent during the run [s]; eval_s: validation time [s]; warmup_s: the warm-up
        update's time, compile excluded [s] (0 without ``warmup``).
      final_stage: with ``run(finalists=n, final_validation=...)``: ``n`` (finalists scored), ``envs`` (their
        batch), ``val1`` (their first-stage validation losses), ``val2`` (on the final batch), ``env_steps`` (its
        cost, in :attr:`val_env_steps`), ``chosen`` (index of the answer) and ``first_stage_best`` (the answer
        the first stage alone would have returned, flat); ``None`` without it.

    ``env_steps`` counts the method's own (training) rollouts; the validations are counted apart
    (:attr:`val_env_steps`, :meth:`val_env_steps_at`): a method that scores K candidates every iteration
    (:func:`impedax.tuning.methods.many`) spends K x the validation batch on them each time.
    """

    method: str
    x: Any
    params: Any
    best_val: float
    final_x: Any
    final_val: Any
    history: List[dict]
    snapshots: List[tuple]
    stopped: str
    compile_s: float
    eval_s: float
    warmup_s: float = 0.0
    final_stage: Optional[dict] = None

    @property
    def env_steps(self) -> int:
        return self.history[-1]["env_steps"] if self.history else 0

    @property
    def val_env_steps(self) -> int:
        """Env-steps of all validations of the run (not in :attr:`env_steps`)."""
        return self.history[-1].get("val_env_steps", 0) if self.history else 0

    def val_env_steps_at(self, env_steps: float) -> int:
        """Validation env-steps spent until the training env-steps reached ``env_steps`` (that iteration's
        validation included)."""
        out = 0
        for h in self.history:
            if h["env_steps"] > env_steps:
                break
            out = h.get("val_env_steps", 0)
        return out

    @property
    def wall_s(self) -> float:
        return self.history[-1]["wall_s"] if self.history else 0.0

    def at(self, env_steps: Optional[float] = None, wall_s: Optional[float] = None):
        """The best answer found within ``env_steps`` and/or ``wall_s`` (from :attr:`snapshots`), or ``None``."""
        best = None
        for s, w, x, v in self.snapshots:
            if (env_steps is None or s <= env_steps) and (wall_s is None or w <= wall_s):
                best = (s, w, x, v)
        return best

    def curve(self, key="best_val"):
        """(env_steps, wall_s, values) arrays of a history column."""
        h = [r for r in self.history if key in r]
        return (np.asarray([r["env_steps"] for r in h]), np.asarray([r["wall_s"] for r in h]),
                np.asarray([r[key] for r in h], float))

    def to_json(self, path: Union[str, Path]):
        from impedax.tuning.io import params_to_json

        out = dict(method=self.method, best_val=self.best_val, stopped=self.stopped, compile_s=self.compile_s,
                   eval_s=self.eval_s, warmup_s=self.warmup_s, env_steps=self.env_steps, wall_s=self.wall_s,
                   val_env_steps=self.val_env_steps,
                   final_stage=None if self.final_stage is None else {
                       k: (np.asarray(v).tolist() if k == "first_stage_best" else v) for k, v in self.final_stage.items()},
                   best_params=params_to_json(self.params), final_val=list(map(float, self.final_val)),
                   history=self.history)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(out, indent=1, default=float))


def _compile_total(obj) -> float:
    return float(sum(obj.compile_s.values()))


def stop_reason(since: int, patience: Optional[int], wall: float, time_limit_s: Optional[float]) -> Optional[str]:
    """The shared stop rule of the tuning loops: ``"early_stop"`` after ``patience`` iterations without
    improvement, ``"time"`` once ``wall`` [s] reaches ``time_limit_s``, else ``None``."""
    if patience is not None and since >= patience:
        return "early_stop"
    if time_limit_s is not None and wall >= time_limit_s:
        return "time"
    return None


def run(method: Method, problem: Problem, x0=None, *, budget_env_steps: Optional[float] = None,
        time_limit_s: Optional[float] = None, max_iters: Optional[int] = None, validation=None,
        eval_every: int = 1, patience: Optional[int] = None, min_delta: float = 1e-3, key=None,
        progress: bool = False, callback: Optional[Callable[[dict], Any]] = None,
        out_dir: Optional[Union[str, Path]] = None, val_pad: int = 0, val_objective=None,
        warmup: bool = False, finalists: int = 0, final_validation=None) -> RunResult:
    """Run ``method`` on ``problem`` until a budget, a time limit, ``max_iters`` or early stopping.

    Args:
      method: a :class:`Method` (:mod:`impedax.tuning.methods`, :mod:`impedax.tuning.blackbox`).
      problem: the :class:`Problem` (objective, training batch size, fresh or fixed envs).
      x0: flat start vector (default: the space's initial parameters).
      budget_env_steps: stop before an iteration would exceed this many training env-steps.
      time_limit_s: stop once the method's wall-clock (compile and validation excluded) reaches this.
      max_iters: stop after this many iterations (default: unlimited; give a budget or a time limit).
      validation: a :class:`impedax.sim.SimState` (from ``env.reset``) on which the method's answers are
        scored every ``eval_every`` iterations and after the last (``eval_every=0``: after the last only,
        the cheapest selection; not with ``patience``); it selects the returned answer and drives
        early stopping. ``None``: no validation (the last answer is returned).
      patience: stop after this many validations without a relative improvement of ``min_delta``.
      key: PRNG key of the run (method init and every update's draws).
      progress: a tqdm bar; callback: called with each history entry.
      out_dir: write ``run.json`` (history, best parameters) and ``best_params.json`` (``save_gains``).
      val_pad: score the answers through a population program of this many candidates (padded), e.g. the
        population size of the black-box methods, so every method shares one compiled validation program.
      warmup: before the timed iterations, one update with its own key whose result is discarded (methods
        that are not ``pure``: one draw of the training batch instead); its time is ``warmup_s``, its
        env-steps are not counted, the run that follows is the same as without it.
      finalists, final_validation: a two-stage selection. The ``finalists`` distinct answers with the lowest
        validation losses over the whole run (every candidate of every validation) are re-scored on
        ``final_validation`` (a :class:`impedax.sim.SimState`, or a sequence of them whose losses are averaged
        weighted by their batch sizes: e.g. larger than ``validation``), and the best there is the answer;
        ``best_val`` is then its final-batch loss (comparable across methods given the same final batch). Its
        env-steps (finalists x final envs x horizon) are added to :attr:`RunResult.val_env_steps` at the last
        iteration, its time to ``eval_s``; :attr:`RunResult.final_stage` records it. Needs ``validation``.
    """
    if budget_env_steps is None and time_limit_s is None and max_iters is None:
        raise ValueError("give budget_env_steps, time_limit_s or max_iters")
    if int(eval_every) < 0 or (int(eval_every) == 0 and patience is not None):
        raise ValueError(f"eval_every must be >= 1, or 0 (after the last iteration only, without patience); "
                         f"got {eval_every} with patience={patience}")
    if int(finalists) < 0 or (int(finalists) > 0) != (final_validation is not None) or \
            (final_validation is not None and validation is None):
        raise ValueError(f"finalists >= 1 needs final_validation and validation (and final_validation needs "
                         f"finalists >= 1); got finalists={finalists}, final_validation "
                         f"{'given' if final_validation is not None else 'None'}, validation "
                         f"{'given' if validation is not None else 'None'}")
    obj, sp = problem.objective, problem.space
    vobj = obj if val_objective is None else val_objective
    key = jax.random.PRNGKey(0) if key is None else key
    key, kinit = jax.random.split(key)
    x0 = sp.ravel(sp.init()) if x0 is None else jnp.asarray(x0, jnp.result_type(float))
    state = method.init(problem, x0, kinit)
    cost = int(method.cost(problem))
    hist: List[dict] = []
    snaps: List[tuple] = []
    best_val, best_x, since, stopped = math.inf, np.asarray(x0, float), 0, "iterations"
    final_val = np.full(1, np.nan)
    env_steps, wall, eval_s, compile0, vcompile0 = 0, 0.0, 0.0, _compile_total(obj), _compile_total(vobj)
    val_steps = 0
    warmup_s = 0.0
    if warmup:
        wkey = jax.random.fold_in(key, 0x7FFFFFFF)  # not from the run's key stream: the run is unchanged
        c0, t0 = _compile_total(obj), time.perf_counter()
        if method.pure:
            jax.block_until_ready(method.update(problem, state, wkey)[0])
        else:
            jax.block_until_ready(problem.draw(wkey))
        warmup_s = time.perf_counter() - t0 - (_compile_total(obj) - c0)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(desc=method.name, unit="it")

    horizon = int(getattr(vobj, "n_steps", 0))  # an objective without a horizon runs no rollout
    pool: List[tuple] = []  # (val, x): the best ``finalists`` distinct answers validated so far

    def score(cands, batch):
        """Validation losses of the (n, d) candidates on ``batch`` and its env-steps (padding not counted)."""
        nonlocal eval_s
        c0, t0 = _compile_total(vobj), time.perf_counter()
        cands = jnp.asarray(cands, jnp.result_type(float))
        n = cands.shape[0]
        padded = jnp.concatenate([cands, jnp.broadcast_to(cands[-1:], (val_pad - n, cands.shape[1]))]) \
            if val_pad > n else cands
        v = np.asarray(vobj.population(padded, batch)[0], float)[:n]
        eval_s += time.perf_counter() - t0 - (_compile_total(vobj) - c0)
        return v, (n * int(np.shape(batch.time)[0]) * horizon if horizon else 0)

    def validate():
        nonlocal val_steps
        cands = np.asarray(method.candidates(state))
        v, steps = score(cands, validation)
        val_steps += steps
        if finalists:
            for vj, xj in zip(v, cands):
                if math.isfinite(vj) and not any(np.array_equal(xj, x) for _, x in pool):
                    pool.append((float(vj), np.array(xj, float)))
            pool.sort(key=lambda t: t[0])
            del pool[int(finalists):]
        return cands, v

    i = 0
    while max_iters is None or i < max_iters:
        if budget_env_steps is not None and env_steps + cost > budget_env_steps:
            stopped = "budget"
            break
        key, sub = jax.random.split(key)
        c0, t0 = _compile_total(obj), time.perf_counter()
        state, info = method.update(problem, state, sub)
        jax.block_until_ready(state)
        dt = time.perf_counter() - t0 - (_compile_total(obj) - c0)
        wall += dt
        env_steps += int(info.get("env_steps", cost))
        loss = float(info.get("loss", math.nan))
        h = dict(iteration=i, loss=loss, env_steps=env_steps, wall_s=wall, dt_s=dt,
                 info={k: v for k, v in info.items() if k not in ("loss", "env_steps")})
        last = (time_limit_s is not None and wall >= time_limit_s) or (max_iters is not None and i + 1 >= max_iters) \
            or (budget_env_steps is not None and env_steps + cost > budget_env_steps)
        if validation is not None and ((eval_every and i % int(eval_every) == 0) or last):
            cands, v = validate()
            final_val = v
            j = int(np.argmin(np.where(np.isfinite(v), v, np.inf)))
            if math.isfinite(v[j]) and v[j] < best_val:
                since = 0 if (not math.isfinite(best_val) or v[j] < best_val - min_delta * abs(best_val)) else since + 1
                best_val, best_x = float(v[j]), cands[j]
                snaps.append((env_steps, wall, best_x, best_val))
            else:
                since += 1
            h.update(val=v.tolist(), best_val=best_val)
        h["val_env_steps"] = val_steps
        hist.append(h)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4g}", val=f"{best_val:.4g}")
        if callback is not None:
            callback(h)
        i += 1
        if i == 1 and not math.isfinite(loss):
            stopped = "non_finite"
            break
        reason = stop_reason(since, patience if validation is not None else None, wall, time_limit_s)
        if reason is not None:
            stopped = reason
            break
    if bar is not None:
        bar.close()
    final_x = np.asarray(method.candidates(state))
    if validation is None:
        best_x = final_x[0]
        best_val = math.nan
        snaps.append((env_steps, wall, best_x, best_val))
    stage = None
    if finalists and pool:
        batches = list(final_validation) if isinstance(final_validation, (list, tuple)) and \
            not hasattr(final_validation, "time") else [final_validation]  # a NamedTuple state is one batch
        xs = np.stack([x for _, x in pool])
        sizes = np.asarray([int(np.shape(b.time)[0]) for b in batches], float)
        scored = [score(xs, b) for b in batches]
        v2 = np.sum([v * w for (v, _), w in zip(scored, sizes)], 0) / sizes.sum()
        steps2 = sum(st for _, st in scored)
        val_steps += steps2
        hist[-1]["val_env_steps"] = val_steps
        j = int(np.argmin(np.where(np.isfinite(v2), v2, np.inf)))
        stage = dict(n=len(pool), envs=int(sizes.sum()), val1=[v for v, _ in pool], val2=v2.tolist(),
                     env_steps=int(steps2), chosen=j, first_stage_best=best_x)
        if math.isfinite(v2[j]):
            best_x, best_val = xs[j], float(v2[j])
    res = RunResult(method=method.name, x=best_x, params=sp.constrain(sp.unravel(jnp.asarray(best_x))),
                    best_val=best_val, final_x=final_x, final_val=final_val, history=hist, snapshots=snaps,
                    stopped=stopped, compile_s=_compile_total(obj) - compile0 + (
                        0.0 if vobj is obj else _compile_total(vobj) - vcompile0), eval_s=eval_s, warmup_s=warmup_s,
                    final_stage=stage)
    if out_dir is not None:
        from impedax.tuning.io import save_gains

        out = Path(out_dir)
        res.to_json(out / "run.json")
        save_gains(out / "best_params.json", res.params, meta=dict(method=method.name, best_val=best_val,
                                                                   env_steps=res.env_steps))
    return res
