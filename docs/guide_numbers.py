"""Regenerate the numbers of docs/GUIDE.md that need longer runs than a test (output: docs/guide_numbers.txt).

    python docs/guide_numbers.py > docs/guide_numbers.txt

Each line names the GUIDE section, the command (CLI) or call that produced it, and the value. The cheap
numbers (filter time constants, Cartesian inertia at home, drift bound at 2 envs x 2 s) are tests:
tests/test_guide_claims.py. MuJoCo C backend, float32 controller (the CLI's defaults), on this machine.
"""

import contextlib
import io
import json
import platform
import sys
import tempfile

import numpy as np


def demo(*argv):
    from impedax.cli import main

    with tempfile.TemporaryDirectory() as out:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = main(["demo", *argv, "--out", out])
        assert code == 0, buf.getvalue()
        with open(f"{out}/metrics.json") as f:
            return json.load(f), buf.getvalue()


def render_timing(n=20):
    """Headless rendering: ms per 320 x 240 frame of the Panda, with and without shadows (best of 3 runs)."""
    import time

    from impedax import render, robots, sim

    render.setup_gl()
    env = sim.Env(robots.load("panda"), backend="mujoco")
    q = np.repeat(np.asarray(env.home.q)[None], n, axis=0)
    qpos = render.qpos_frames(env, q)
    for shadows in (True, False):
        render.render_frames(env, qpos[:2], shadows=shadows)  # context and model upload
        best = min(_timed(lambda: render.render_frames(env, qpos, shadows=shadows)) for _ in range(3))
        print(f"Headless rendering | render.render_frames(320 x 240, shadows={shadows}) via {render.gl_backend()} | "
              f"{best / n * 1e3:.0f} ms per frame")


def _timed(fn):
    import time

    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main():
    import impedax

    print(f"# impedax {impedax.__version__}, python {platform.python_version()}, {platform.machine()}")
    for mode in ("damped", "exact"):
        argv = ("--task", "reach", "--nullspace", mode, "--envs", "16", "--steps", "4000")
        m, _ = demo(*argv)
        pe = np.asarray(m["per_env"]["final_position_error"]) * 1e3
        oe = np.asarray(m["per_env"]["final_orientation_error"]) * 1e3
        print(f"Nullspace drift | impedax demo {' '.join(argv)} | final position error mean {pe.mean():.2f} mm, "
              f"max {pe.max():.2f} mm; orientation mean {oe.mean():.2f} mrad")
    argv = ("--task", "hold", "--force", "0", "0", "10", "--envs", "2")
    _, text = demo(*argv)
    line = next(ln for ln in text.splitlines() if ln.startswith("Hooke"))
    print(f"Tuning guidance | impedax demo {' '.join(argv)} | {line}")
    render_timing()
    sys.stdout.flush()


if __name__ == "__main__":
    main()
