import os
import sys
from pathlib import Path

# The suite is compile-bound (most tests run in seconds once XLA has compiled them), so it compiles with cheaper XLA
# CPU options than a user's default: the elemental emitter instead of the MLIR fusion emitters
# (--xla_cpu_use_fusion_emitters=false) and LLVM -O0 (--xla_backend_optimization_level=0). Same HLO passes (the same
# fusions and kernels), results to roundoff. Whole suite, 2-core development CPU, back to back: 1303 s (XLA's
# default) -> 888 s (elemental emitter) -> 623 s (both). Set before any test initialises XLA, so every worker and
# subprocess (notebook kernels, the distributed test) inherits them. Tests of what the default pipeline compiles
# pin it per program (test_kernels' counts, test_realtime's bitwise equality). IMPEDAX_TEST_XLA_DEFAULT=1: the
# whole suite on XLA's default pipeline.
if os.environ.get("IMPEDAX_TEST_XLA_DEFAULT") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    for _flag in ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0"):
        if _flag.split("=")[0] not in _flags:
            _flags = (_flags + " " + _flag).strip()
    os.environ["XLA_FLAGS"] = _flags

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/reference_impl.py and helpers

# The test files, longest first (file totals of `--durations=0` of the whole suite with the options above, 2-core
# AMD EPYC development CPU, 2026-12-18 (session 22; 497 s wall): sim 167 s, tuning 128, notebooks 94, diagnostics 91,
# constraint_grad 65, cli 64, controller 64, tree_grad 60, kernels 41, distributed 36, measure 24, kinematics 23; the
# rest < 17 each): with `-n 2 --dist loadfile` the workers take whole files from this queue, long ones first, short
# ones filling the gaps at the end (xdist's default queues by number of tests: the few-test, long notebooks and
# distributed files came late). Files not listed keep their order.
LONGEST_FIRST = ["test_sim.py", "test_tuning.py", "test_notebooks.py", "test_diagnostics.py", "test_constraint_grad.py",
                 "test_fused.py", "test_cli.py", "test_controller.py", "test_tree_grad.py", "test_kernels.py", "test_distributed.py",
                 "test_measure.py", "test_kinematics.py"]


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # xdist: keep the collection order below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))  # stable: order within a file kept
