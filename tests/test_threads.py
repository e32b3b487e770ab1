"""The thread tuner: it keeps the count with the shortest measured time and measures the others again."""

import torch

from taichi_city.threads import ThreadTuner


def fly(tuner: ThreadTuner, cost: dict[int, float], iterations: int) -> list[int]:
    used = []
    for _ in range(iterations):
        used.append(tuner.current)
        tuner.record(cost[tuner.current] * 1000, 1000)
    return used


def test_tuner_keeps_the_faster_count_and_rechecks(monkeypatch):
    monkeypatch.setattr("taichi_city.threads.usable_cores", lambda: 4)
    before = torch.get_num_threads()
    try:
        tuner = ThreadTuner(recheck=10, warmup=1)
        assert tuner.candidates == [1, 4]
        used = fly(tuner, {1: 1.0, 4: 3.0}, 40)  # a busy machine: one thread is faster
        assert used[:3] == [1, 1, 4]  # warm-up, then one trial of each
        assert tuner.best == 1 and torch.get_num_threads() == 1
        assert used[3:].count(4) <= 40 // 10  # at most one re-check iteration per `recheck`
        used = fly(tuner, {1: 1.0, 4: 0.4}, 30)  # the machine went quiet: all cores win once re-checked
        assert tuner.best == 4 and used[-5:] == [4] * 5
    finally:
        torch.set_num_threads(before)


def test_fixed_count_is_pinned():
    before = torch.get_num_threads()
    try:
        tuner = ThreadTuner(fixed=1)
        assert fly(tuner, {1: 1.0}, 5) == [1] * 5 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
