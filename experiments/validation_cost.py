"""The validation's env-steps of a tune_gains.py run, counted from its results.json (for runs made before
tune_gains recorded ``val_env_steps``; newer runs carry the same numbers).

Every validation scores K candidates (``--learners`` for ``many`` / ``many_proj``, 1 otherwise) on
``--val-envs`` envs for T steps; the curves of results.json have one entry per validation. Per task and method:
the training env-steps to the answer (the best validation) and to the target (the best black-box validation
loss), the validation env-steps spent until then, and the ratio of the best black-box method's to this method's
env-steps with and without them.

    python experiments/validation_cost.py experiments/results/cpu/spanda_many16_seed0 [more run folders]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

MANY = ("many", "many_proj")
BLACKBOX = ("cmaes", "sep_cmaes", "es_proj", "random", "bo")


def costs(doc: dict) -> dict:
    """``{task: {method: {...}}}`` of one results.json document (see the module docstring)."""
    a = doc["args"]
    per = int(a.get("val_envs") or a["n_envs"]) * int(a["horizon"])
    out = {}
    for task, t in doc["tasks"].items():
        rows = {}
        for m, c in t["curves"].items():
            k = int(a["learners"]) if m.partition(":")[0] in MANY else 1
            steps, best = np.asarray(c["env_steps"], float), np.asarray(c["best_val"], float)
            j = int(np.argmin(best))  # the first validation at the final best
            row = dict(candidates_per_validation=k, validations=len(steps), answer_env_steps=float(steps[j]),
                       answer_val_env_steps=float((j + 1) * k * per), total_val_env_steps=float(len(steps) * k * per))
            target = t.get("target_loss")
            hit = [] if target is None else np.flatnonzero(best <= target)
            if len(hit):
                row.update(target_env_steps=float(steps[hit[0]]), target_val_env_steps=float((hit[0] + 1) * k * per))
            rows[m] = row
        bb = [m for m in rows if m.partition(":")[0] in BLACKBOX]
        for m, row in rows.items():
            if m in bb or not bb:
                continue
            for key in ("answer", "target"):
                if f"{key}_env_steps" not in row:
                    continue
                ref = min(rows[b]["answer_env_steps"] for b in bb)
                ref_v = min(rows[b]["answer_env_steps"] + rows[b]["answer_val_env_steps"] for b in bb)
                row[f"{key}_ratio"] = ref / row[f"{key}_env_steps"]
                row[f"{key}_ratio_with_val"] = ref_v / (row[f"{key}_env_steps"] + row[f"{key}_val_env_steps"])
        out[task] = rows
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="tune_gains.py output folders (with results.json)")
    a = p.parse_args(argv)
    out = {}
    for run in a.runs:
        out[run] = costs(json.loads((Path(run) / "results.json").read_text()))
        for task, rows in out[run].items():
            for m, r in rows.items():
                extra = "".join(f", {k} {r[k + '_ratio']:.1f}x / {r[k + '_ratio_with_val']:.1f}x with validation"
                                for k in ("answer", "target") if k + "_ratio" in r)
                print(f"{run} {task} {m}: answer at {r['answer_env_steps']:.3g} env-steps + "
                      f"{r['answer_val_env_steps']:.3g} validation ({r['candidates_per_validation']} candidates x "
                      f"{r['validations']} validations in all){extra}")
    return out


if __name__ == "__main__":
    main()
