"""Why did a gradient method stop short of a black-box answer? The loss along the straight line between the two
tuned answers, and with each differing gain moved alone, on MuJoCo's C engine.

A bump on the line between the gradient method's answer ``A`` and the black-box one ``C`` (the loss rising before
it falls) means that ``A`` is a local minimum that descent from the default does not leave; a line falling
monotonically from ``A`` to ``C`` means the descent was cut short (learning rate, budget) instead. The line runs
in the spaces' unconstrained coordinates (where the methods search), ``theta(t) = (1 - t) theta_A + t theta_C``.
Then each element ``i`` whose sigmoid coordinate differs by more than ``--min-du`` between the two: the loss with
element ``i`` alone moved from ``A``'s value to ``C``'s (a scan of ``--element-points``), and ``C`` with element
``i`` set to ``A``'s. Scores use tune_gains' test envs
(seeds 10 000 + i) through :func:`bound_gap.c_engine_scorer`.

    python experiments/gain_slice.py --run experiments/results/gpu/2026-12-17-s12/call3/tiiwa_track \\
        --out experiments/results/cpu/gain_slice_iiwa

``--blackbox-run``: the answer C from another run of the same task and test envs.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bound_gap import open_run, run_parser  # noqa: E402


def parse(argv=None):
    p = run_parser(__doc__, 1, "out/gain_slice")
    p.add_argument("--gradient", default="adam_proj", help="method of the answer A")
    p.add_argument("--blackbox", default="cmaes", help="method of the answer C")
    p.add_argument("--blackbox-run", default=None, help="tune_gains.py folder of the answer C (default: --run)")
    p.add_argument("--points", type=int, default=11, help="points on the line, ends included")
    p.add_argument("--element-points", type=int, default=6, help="points of each element's scan, ends included")
    p.add_argument("--min-du", type=float, default=0.1, help="elements moved alone: |u_A - u_C| above this")
    return p.parse_args(argv)


def element_names(space, gains) -> list[str]:
    """A name per element of ``space.ravel`` (``stiffness[3]``, ...): the gains pytree's field paths where its
    leaves line up with the unconstrained parameters', else the latter's paths."""
    import jax

    flat = lambda t: jax.tree_util.tree_flatten_with_path(t)[0]  # noqa: E731
    named, raw = flat(gains), flat(space.unconstrain(gains))
    if [np.size(x) for _, x in named] != [np.size(x) for _, x in raw]:
        named = raw
    names = []
    for path, leaf in named:
        base = jax.tree_util.keystr(path).lstrip(".")
        size = int(np.size(leaf))
        names += [base] if size == 1 else [f"{base}[{i}]" for i in range(size)]
    return names


def main(argv=None):
    a = parse(argv)
    import jax
    import jax.numpy as jnp

    from impedax import tuning

    run, _, task, space, score = open_run(a)
    load = lambda r, m: tuning.load_policy(Path(r) / task / f"{m}_params.json")[1]  # noqa: E731
    gA, gC = load(run, a.gradient), load(a.blackbox_run or run, a.blackbox)
    tA, tC = (np.asarray(space.ravel(space.unconstrain(g)), float) for g in (gA, gC))
    at = lambda v: space.constrain(space.unravel(jnp.asarray(v, jnp.float32)))  # noqa: E731
    t0 = time.perf_counter()

    line = []
    for t in np.linspace(0.0, 1.0, a.points):
        line.append(dict(t=float(t), loss=score(at((1 - t) * tA + t * tC))))
        print(f"  t = {t:.2f}: {line[-1]['loss']:.4f}", flush=True)
    losses = np.array([p["loss"] for p in line])
    bump = float(np.max(losses) - max(losses[0], losses[-1]))  # > 0: the line rises above both ends

    uA, uC = np.asarray(jax.nn.sigmoid(tA)), np.asarray(jax.nn.sigmoid(tC))
    names, moves = element_names(space, gA), []
    for i in np.flatnonzero(np.abs(uA - uC) > a.min_du):
        scan = []
        for t in np.linspace(0.0, 1.0, a.element_points)[1:]:  # element i alone from A's value to C's
            v = tA.copy()
            v[i] = (1 - t) * tA[i] + t * tC[i]
            scan.append(dict(t=float(t), u=float(jax.nn.sigmoid(v[i])), loss=score(at(v))))
        vC = tC.copy()
        vC[i] = tA[i]
        moves.append(dict(element=names[i], u_A=float(uA[i]), u_C=float(uC[i]), scan_from_A=scan,
                          A_with_C_value=scan[-1]["loss"], C_with_A_value=score(at(vC))))
        print(f"  {names[i]}: u {uA[i]:.3f} (A) vs {uC[i]:.3f} (C); alone from A: "
              + ", ".join(f"{p['loss']:.4f}" for p in scan) + f"; C with A's value {moves[-1]['C_with_A_value']:.4f}",
              flush=True)
    doc = dict(args=vars(a), task=task, n_test_envs=a.n_envs * a.chunks, loss_A=line[0]["loss"], loss_C=line[-1]["loss"],
               line=line, bump_above_ends=bump, single_moves=moves, wall_s=time.perf_counter() - t0)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gain_slice.json").write_text(json.dumps(doc, indent=1))
    print(f"A ({a.gradient}) {line[0]['loss']:.4f}, C ({a.blackbox}) {line[-1]['loss']:.4f}; the line's highest point "
          f"{'is ' + format(bump, '.4f') + ' above both ends (a barrier)' if bump > 0 else 'is an end (no barrier)'}")
    print(f"wrote {out / 'gain_slice.json'}")
    return doc


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
