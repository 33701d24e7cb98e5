"""Learning curves of methods from several ``tune_gains.py`` runs on one figure (same task, same test set).

Runs of one set-up that differ only in their methods or flags (e.g. one ``--smooth-alpha`` per run) are
compared on one plot: best validation loss against training env-steps and wall-clock, as in
``curves_<task>.png``. Each entry is ``RUN_DIR:METHOD`` (the method's label in that run's ``results.json``),
optionally ``=LABEL``; the runs must share the task, horizon and validation batch (checked)::

    python experiments/plot_runs.py --task panda_wipe --out experiments/results/cpu/swipe_compare.png \\
      experiments/results/cpu/twipe_cpu_long:adam_proj experiments/results/cpu/twipe_cpu_long:cmaes \\
      experiments/results/cpu/swipe_long_a02:smooth_proj='smooth_proj alpha 0.2'
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tune_gains import plot_curves  # noqa: E402

#: what two runs must share for their validation losses to be comparable
SAME = ("horizon", "n_envs", "seed", "params", "truncate", "test_envs")


def parse_entry(s: str):
    """``RUN_DIR:METHOD[=LABEL]`` -> (run dir, method, label); the label's first word decides the line style
    (a gradient method's label solid, others dashed), so keep the method's name first."""
    left, _, label = s.partition("=")
    run, _, method = left.rpartition(":")
    if not run or not method:
        raise ValueError(f"entry {s!r}: give RUN_DIR:METHOD[=LABEL]")
    return Path(run), method, label or f"{method} ({Path(run).name})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("entries", nargs="+", help="RUN_DIR:METHOD[=LABEL]")
    p.add_argument("--task", required=True, help="task name in the runs' results.json (e.g. panda_wipe)")
    p.add_argument("--out", required=True, help="PNG path")
    p.add_argument("--title", default=None)
    a = p.parse_args(argv)
    curves, default, ref = {}, None, None
    for e in a.entries:
        try:
            run, method, label = parse_entry(e)
        except ValueError as err:
            p.error(str(err))
        f = run / "results.json"
        if not f.is_file():
            p.error(f"{f}: no such file")
        res = json.loads(f.read_text())
        if a.task not in res["tasks"]:
            p.error(f"{f}: no task {a.task!r} (has {sorted(res['tasks'])})")
        args = {k: res["args"].get(k) for k in SAME}
        if ref is None:
            ref = (f, args)
        elif args != ref[1]:
            p.error(f"{f} and {ref[0]} differ in {[k for k in SAME if args[k] != ref[1][k]]}: not comparable")
        task = res["tasks"][a.task]
        if method not in task["curves"]:
            p.error(f"{f}: no method {method!r} (has {sorted(task['curves'])})")
        curves[label] = task["curves"][method]
        default = task["methods"].get("default", {}).get("final_loss", default)
    plot_curves(a.title or a.task, curves, default, Path(a.out))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
