import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/reference_impl.py and helpers

# The test files, longest first (file totals of `--durations=0` on the loaded 2-core CPU, 2026-12-16: sim 387 s,
# controller 295, notebooks 272, tuning 267, distributed 138, kinematics 59, cli 54, measure 34; the rest < 20 each):
# with `-n 2 --dist loadfile` the workers take whole files from this queue, long ones first, short ones filling
# the gaps at the end (xdist's default queues by number of tests: the few-test, long notebooks and distributed
# files came late). Replaying that run's file times through the scheduler: 847 s instead of 868 s (lower bound
# 809 s), a small gain. Files not listed keep their order, after these.
LONGEST_FIRST = ["test_sim.py", "test_controller.py", "test_notebooks.py", "test_tuning.py", "test_distributed.py",
                 "test_kinematics.py", "test_cli.py", "test_measure.py"]


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # xdist: keep the collection order below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))  # stable: order within a file kept
