"""Shared fixtures: Taichi on the CPU, started once per test session and started again between test
modules once many field trees exist.

Every Taichi field allocated after a kernel has run opens a new SNode tree, and a Taichi program holds at
most 512 of them (more crash the process in `from_numpy`); the suite builds several hundred envs, so it
starts a fresh program between modules when the count passes `TREES_BEFORE_RESTART`.
"""

import os

import pytest

from taichi_city.runtime import init_taichi

TREES_BEFORE_RESTART = int(os.environ.get("TAICHI_CITY_TEST_TREES", "256"))
"""SNode trees after which the next test module starts a fresh Taichi program (a module adds well under 256)."""


@pytest.fixture(scope="session", autouse=True)
def taichi_cpu():
    init_taichi("cpu")


@pytest.fixture(scope="module", autouse=True)
def taichi_trees_bounded(taichi_cpu):
    import taichi as ti

    if ti.lang.impl.get_runtime().prog.get_snode_tree_size() > TREES_BEFORE_RESTART:
        ti.reset()
        init_taichi("cpu")
    yield
