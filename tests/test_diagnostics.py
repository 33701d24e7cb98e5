"""experiments/gain_slice.py (why a gradient answer stopped short of a black-box one) on a synthetic run folder:
two answers differing in one gain, scored on MuJoCo's C engine at toy size. The element scan must name and move
the differing gain, and its end (A with C's value) is C itself: any index slip between names, the line and the
scan shows as a mismatch."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))


def test_gain_slice_moves_and_names_the_differing_gain(tmp_path):
    import gain_slice

    from impedax import tuning
    from impedax.sim import tasks

    task = "panda_track"
    run = tmp_path / "run"
    (run / task).mkdir(parents=True)
    (run / "results.json").write_text(json.dumps({"tasks": {task: {"methods": {}}}}))
    g = tasks.get(task).gains_space().constrain(tasks.get(task).gains_space().init())
    gC = dataclasses.replace(g, stiffness=jnp.asarray(g.stiffness).at[3].set(400.0))
    tuning.save_gains(run / task / "adam_proj_params.json", g)
    tuning.save_gains(run / task / "cmaes_params.json", gC)
    doc = gain_slice.main(["--run", str(run), "--n-envs", "2", "--horizon", "40", "--points", "3",
                           "--element-points", "2", "--out", str(tmp_path / "out")])
    assert [m["element"] for m in doc["single_moves"]] == ["stiffness[3]"]
    move = doc["single_moves"][0]
    assert move["u_C"] > move["u_A"]
    np.testing.assert_allclose(move["A_with_C_value"], doc["loss_C"], rtol=1e-6)
    np.testing.assert_allclose(move["C_with_A_value"], doc["loss_A"], rtol=1e-6)
    assert doc["loss_A"] != doc["loss_C"]  # the gain matters over 40 ms of tracking
    assert (tmp_path / "out" / "gain_slice.json").exists()


def test_roughness_separates_a_line_a_staircase_and_noise():
    """wipe_solver_smoothness.roughness against closed forms: 0 on a line, ~0 on a smooth curve, sqrt(3) on
    independent noise, sqrt(2) on a staircase of isolated jumps (each jump one first and two second differences)."""
    from wipe_solver_smoothness import roughness

    h = np.linspace(-1, 1, 401)
    assert roughness(3 * h + 1) < 1e-9
    assert roughness(h ** 2) < 0.02
    noise = np.random.default_rng(0).normal(size=20_000)
    assert abs(roughness(noise) - np.sqrt(3)) < 0.03
    stairs = np.repeat(np.arange(16.0), 25)  # 15 interior jumps
    assert abs(roughness(stairs) - np.sqrt(2)) < 0.01
