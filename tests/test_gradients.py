"""Gradient options of the rollout (impedax.sim.remat): parsing. The same results of each option (loss and
largest relative gradient difference to the baseline, through MJX) are measured by
experiments/bench_gradients.py --variants: an MJX reverse-mode compile takes minutes on the CI's CPU."""

import pytest

from impedax.sim import remat


def test_remat_parse():
    assert remat.parse(False) == (False, None, 1)
    assert remat.parse(True) == remat.parse("step") == (True, None, 1)
    assert remat.parse("every:5") == (False, None, 5)
    per_step, policy, every = remat.parse("solver")
    assert per_step and policy is not None and every == 1
    for bad in ("every:0", "sometimes", 3):
        with pytest.raises(ValueError):
            remat.parse(bad)
