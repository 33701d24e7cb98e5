import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/reference_impl.py and helpers

# The test files, longest first (their measured running time on the loaded 2-core CPU, `--durations=0`): with
# `-n 2 --dist loadfile` the workers take whole files from this queue, so the long files (one MJX reverse-mode
# compile each of minutes, the notebooks' kernels) start first and the short ones fill the gaps at the end,
# instead of xdist's default order (most tests first), which left the few-test, long files (notebooks,
# distributed) for last: one worker ran them alone at the end. Files not listed keep their order, after these.
LONGEST_FIRST = ["test_tuning.py", "test_sim.py", "test_notebooks.py", "test_distributed.py", "test_controller.py",
                 "test_measure.py", "test_cli.py"]


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # xdist: keep the collection order below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))  # stable: order within a file kept
