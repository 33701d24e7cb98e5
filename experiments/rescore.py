"""Score tuned answers on one large held-out set on MuJoCo's C engine, with paired differences.

Each answer (``--answers RUN:METHOD ...``: a tune_gains.py output folder and one of its methods, whose
``<task>/<method>_params.json`` is scored with the policy it names) is rolled out on the same ``--chunks`` x ``--n-envs`` randomized envs
(keys ``--seed0 + i``; the default 40 000 draws a set that no tuning run trained, validated or tested on), for
``--horizon`` control steps, on MuJoCo's C engine: another simulator than the MJX the runs tuned and tested on.
Per answer: the mean loss and its standard error over envs. Per pair (``--pairs A:B ...`` of answer indices, or
every answer against the first): the mean of the per-env differences ``L_A - L_B`` on the same envs, its standard
error and 95 % interval (normal), and the relative difference of the means. All answers must share one task.

    R=experiments/results/cpu
    python experiments/rescore.py --answers $R/siiwa_single16_full_seed0:adam_proj $R/siiwa_many16_full_seed0:cmaes \\
        --out $R/rescore_iiwa_seed0

Writes ``rescore.json`` and ``rescore.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bound_gap import c_engine_scorer  # noqa: E402


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--answers", nargs="+", required=True, help="RUN:METHOD (a tune_gains.py folder and a method)")
    p.add_argument("--pairs", nargs="*", default=None,
                   help="I:J answer indices to compare (default: each answer against answer 0)")
    p.add_argument("--n-envs", type=int, default=128)
    p.add_argument("--chunks", type=int, default=8, help="chunks of --n-envs (keys --seed0 + i)")
    p.add_argument("--seed0", type=int, default=40_000)
    p.add_argument("--horizon", type=int, default=300)
    p.add_argument("--out", default="out/rescore")
    a = p.parse_args(argv)
    for spec in a.answers:
        if ":" not in spec:
            p.error(f"--answers {spec!r}: RUN:METHOD")
    n = len(a.answers)
    if a.pairs is None:
        a.pairs = [f"{i}:0" for i in range(1, n)]
    try:
        a.pairs = [tuple(int(x) for x in q.split(":")) for q in a.pairs]
    except ValueError:
        p.error("--pairs I:J with integer answer indices")
    if any(len(q) != 2 or not all(0 <= x < n for x in q) for q in a.pairs):
        p.error(f"--pairs I:J with 0 <= I, J < {n}")
    return a


def answer_task(spec: str) -> tuple[Path, str, str]:
    """``(params file, task, method)`` of ``RUN:METHOD`` (the run's only task)."""
    run, _, method = spec.rpartition(":")
    tasks = list(json.loads((Path(run) / "results.json").read_text())["tasks"])
    if len(tasks) != 1:
        raise SystemExit(f"{run}: {len(tasks)} tasks; give a run of one task")
    path = Path(run) / tasks[0] / f"{method}_params.json"
    if not path.exists():
        raise SystemExit(f"{spec}: no {path}")
    return path, tasks[0], method


def paired(la, lb):
    """Paired comparison of per-env losses on the same envs: mean difference, its standard error, the 95 %
    normal interval and the relative difference of the means (``(mean_a - mean_b) / mean_b``)."""
    la, lb = np.asarray(la, float), np.asarray(lb, float)
    d = la - lb
    se = float(np.std(d, ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    m = float(np.mean(d))
    return dict(mean_diff=m, se=se, ci95=[m - 1.96 * se, m + 1.96 * se], rel=m / float(np.mean(lb)))


def main(argv=None):
    a = parse(argv)
    from impedax import tuning

    found = [answer_task(s) for s in a.answers]
    tasks = {t for _, t, _ in found}
    if len(tasks) != 1:
        raise SystemExit(f"answers of several tasks: {sorted(tasks)}")
    task = tasks.pop()
    _, score = c_engine_scorer(task, a.n_envs, a.chunks, a.horizon, seed0=a.seed0)
    n = a.n_envs * a.chunks
    rows, per_env = [], []
    t0 = time.perf_counter()
    for spec, (path, _, method) in zip(a.answers, found):
        policy, params, _ = tuning.load_policy(path)  # constant gains, a schedule or an MLP
        ls = score.per_env(params, policy)
        per_env.append(ls)
        rows.append(dict(answer=spec, method=method, mean=float(ls.mean()), se=float(ls.std(ddof=1) / np.sqrt(n)),
                         finite=bool(np.all(np.isfinite(ls)))))
        print(f"  {spec}: {rows[-1]['mean']:.5f} +- {rows[-1]['se']:.5f} ({n} envs, {time.perf_counter() - t0:.0f} s)",
              flush=True)
    pairs = []
    for i, j in a.pairs:
        pairs.append(dict(a=a.answers[i], b=a.answers[j], **paired(per_env[i], per_env[j])))
        q = pairs[-1]
        print(f"  [{i}] - [{j}]: {q['mean_diff']:+.5f} (95 % {q['ci95'][0]:+.5f} .. {q['ci95'][1]:+.5f}; "
              f"{100 * q['rel']:+.3f} %)", flush=True)
    doc = dict(args=vars(a), task=task, engine="mujoco (C)", n_envs=n, answers=rows, pairs=pairs,
               wall_s=time.perf_counter() - t0)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "rescore.json").write_text(json.dumps(doc, indent=1))
    md = [f"{task}: {n} held-out envs (keys {a.seed0} + i, {a.chunks} x {a.n_envs}), {a.horizon} steps, MuJoCo C engine",
          "", "| # | answer | mean loss | s.e. |", "|---|---|---:|---:|"]
    md += [f"| {k} | `{r['answer']}` | {r['mean']:.5f} | {r['se']:.5f} |" for k, r in enumerate(rows)]
    md += ["", "| pair | mean paired difference | 95 % interval | relative |", "|---|---:|---|---:|"]
    md += [f"| `{q['a']}` - `{q['b']}` | {q['mean_diff']:+.5f} | {q['ci95'][0]:+.5f} .. {q['ci95'][1]:+.5f} | "
           f"{100 * q['rel']:+.3f} % |" for q in pairs]
    (out / "rescore.md").write_text("\n".join(md) + "\n")
    print(f"wrote {out / 'rescore.json'}, rescore.md")
    return doc


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
