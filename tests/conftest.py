"""Shared fixtures: Taichi on the CPU, once per test session."""

import pytest

from taichi_city.runtime import init_taichi


@pytest.fixture(scope="session", autouse=True)
def taichi_cpu():
    init_taichi("cpu")
