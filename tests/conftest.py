import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# The suite is mostly XLA compilation of the same few programs (reacher1d's phases at the smoke sizes) by
# many tests, in the workers and in the `evoctl` processes they start: both read and write one persistent
# compilation cache, EVOCTL_COMPILATION_CACHE's (as a sweep's jobs do), so a program compiled by one test is
# read by the next. The tests that count compilations count the cache's hits with them.
from evoctl.cli import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

# The heaviest test files first, in worker-seconds of a clean-clone run (docs/performance.md, session 16):
# `make test` hands whole files to its two workers in collection order (--dist loadfile with
# --no-loadscope-reorder), so a long file handed out last would run alone at the end. Files not named
# here follow in their usual order; a test's order within its file is kept.
HEAVY_FIRST = (
    "test_train_cli.py",
    "test_envs.py",
    "test_gpu_bench_script.py",
    "test_sharding.py",
    "test_eval_cli.py",
    "test_evocontrol.py",
    "test_bilevel.py",
    "test_launcher.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
