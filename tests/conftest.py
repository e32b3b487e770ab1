"""Shared fixtures: Taichi on the CPU, started afresh for every test module, with a kernel cache of its own.

Compiling a Taichi kernel takes most of the suite's time, and Taichi's offline cache only finds a kernel
again when its fields have the same SNode ids, that is when the same fields were allocated before it in
the same order. A fresh Taichi program per module makes each module's ids depend on that module alone,
so the cache hits whatever ran before it (another module, another xdist worker, a `-k` selection), and a
program never reaches Taichi's limit of 512 SNode trees (more crash the process in `from_numpy`).

Taichi's default cache (100 MB, least recently used entries dropped past that) is shared with every training
and script on the machine, and the suite's kernels take about 66 MB, so the tests and the scripts they start
(they inherit the environment) use a cache folder of their own, `TEST_KERNEL_CACHE`, of up to
`TEST_KERNEL_CACHE_BYTES`. Set
`TI_OFFLINE_CACHE_FILE_PATH` or `TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES` to override either.

The suite compiles its kernels without Taichi's advanced optimisation (`TI_ADVANCED_OPTIMIZATION=0`, which
`ti.init` reads, inherited by the scripts the tests start): the env's kernels compile about 12 times faster
(paper60, nav, 64 envs: 3.9 s against 46.6 s) and step about 1.4 times slower, which the tests' small sizes do
not feel. The semantics are the same, and the parity tests compare with the numpy reference either way;
`TI_ADVANCED_OPTIMIZATION=1 pytest` runs the suite with the kernels users get.
"""

import os
from pathlib import Path

import pytest

TEST_KERNEL_CACHE = Path.home() / ".cache" / "taichi-city-tests"
TEST_KERNEL_CACHE_BYTES = 2**31 - 1  # the most Taichi takes (a 32-bit int)
os.environ.setdefault("TI_OFFLINE_CACHE_FILE_PATH", str(TEST_KERNEL_CACHE))
os.environ.setdefault("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES", str(TEST_KERNEL_CACHE_BYTES))
os.environ.setdefault("TI_ADVANCED_OPTIMIZATION", "0")

from taichi_city.runtime import init_taichi  # noqa: E402  (Taichi reads the variables above at ti.init)


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    """A fresh Taichi program on the CPU for each module (see the module docstring)."""
    import taichi as ti

    ti.reset()
    init_taichi("cpu")
    yield


LONGEST_MODULES = ("test_ppo_cli.py", "test_ppo.py", "test_drawn.py", "test_env_parity.py", "test_env_pool.py",
                   "test_camera_env.py", "test_report.py", "test_gym.py", "test_env_bench.py")
"""Run first, so that the two xdist workers (`-n 2` in pyproject.toml) finish together rather than one of
them starting a long module last; measured with `--durations` (README, Tests). Only the order changes."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    first = {name: i for i, name in enumerate(LONGEST_MODULES)}
    items.sort(key=lambda item: first.get(item.path.name, len(first)))  # stable: each module stays in one piece
