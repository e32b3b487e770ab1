"""The thread choice: the cores other processes leave free, from /proc/stat-like counters (no timing)."""

import os

import pytest
import torch

from taichi_city import threads
from taichi_city.threads import CpuReading, ThreadTuner, next_count, other_load, read_cpu

STAT = """cpu  300 0 100 500 10 0 0 0 0 0
cpu0 100 0 50 300 5 0 0 0 0 0
cpu1 200 0 50 200 5 0 0 0 0 0
intr 12345

"""


@pytest.fixture(autouse=True)
def keep_torch_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)
    threads._pinned = 0


def test_read_cpu_sums_the_cores_we_may_use():
    r = read_cpu([1], STAT, own_s=2.0)
    assert (r.busy, r.total, r.own_s) == (250, 455, 2.0)
    both = read_cpu([0, 1], STAT, own_s=0.0)
    assert (both.busy, both.total) == (400, 910)
    assert read_cpu([7], STAT, own_s=0.0) is None  # a core the file does not list


def test_other_load_subtracts_our_own_time():
    hz = 100.0
    a = CpuReading(busy=0, total=0, own_s=0.0)
    # one second on 2 cores: 150 busy jiffies, 0.5 s of them ours -> others held one core
    assert other_load(a, CpuReading(150, 200, 0.5), 2, hz) == pytest.approx(1.0)
    assert other_load(a, CpuReading(100, 200, 1.0), 2, hz) == 0.0  # all the work was ours
    assert other_load(a, CpuReading(0, 0, 0.0), 2, hz) == 0.0  # no time passed


@pytest.mark.parametrize("current, free, limit, expected", [
    (2, 2.0, 2, 2), (2, 1.0, 2, 1), (2, 1.55, 2, 2), (2, 1.45, 2, 1),  # drop below threads - 0.5 free
    (1, 1.6, 2, 1), (1, 1.7, 2, 2), (1, 2.0, 2, 2),  # rise above threads + 0.65 free: no flipping in between
    (2, 0.1, 2, 1), (8, 3.2, 8, 3), (3, 7.9, 8, 8), (3, 7.9, 4, 4),  # never below 1, never above the share
])
def test_next_count_margins(current, free, limit, expected):
    assert next_count(current, free, limit) == expected


class FakeMachine:
    """Counters of a 2-core machine where others hold `other` cores and we use `ours` (a clock in s)."""

    def __init__(self):
        self.t, self.busy, self.total, self.own = 0.0, 0.0, 0.0, 0.0
        self.other, self.ours = 0.0, 2.0

    def advance(self, seconds: float) -> None:
        self.t += seconds
        self.busy += 100 * seconds * min(2.0, self.other + self.ours)
        self.total += 100 * seconds * 2
        self.own += seconds * min(self.ours, 2.0 - self.other)

    def read(self) -> CpuReading:
        return CpuReading(int(self.busy), int(self.total), self.own)


def tuner_on(m: FakeMachine, **kw) -> ThreadTuner:
    return ThreadTuner(cores=2, read=m.read, clock=lambda: m.t, sleep=m.advance, **kw)


def test_tuner_follows_the_free_cores(monkeypatch):
    monkeypatch.setattr(threads, "_core_ids", lambda: [0, 1])
    m = FakeMachine()
    m.other, m.ours = 1.0, 0.0  # busy from the start; the probe runs while we idle
    tuner = tuner_on(m)
    assert tuner.current == 1 and torch.get_num_threads() == 1
    m.ours = 1.0
    for _ in range(5):  # still busy: one thread, however often asked
        m.advance(0.3)
        assert tuner.update() == 1
    m.other = 0.0  # the other process ended
    m.advance(1.0)
    assert tuner.update() == 2 and torch.get_num_threads() == 2
    m.advance(0.5)  # not a full interval: no new reading
    m.other = 1.0
    assert tuner.update() == 2
    m.ours = 2.0  # it came back while we run two threads: it gets only part of a core, still enough to drop
    m.advance(1.0)
    m.other = 0.7
    assert tuner.update() == 1


def test_quiet_machine_uses_every_core(monkeypatch):
    monkeypatch.setattr(threads, "_core_ids", lambda: [0, 1])
    m = FakeMachine()
    m.ours = 0.0
    tuner = tuner_on(m)
    assert tuner.current == 2 and tuner.other == 0.0


def test_fixed_and_pinned_counts_are_kept(monkeypatch):
    monkeypatch.setattr(threads, "_core_ids", lambda: [0, 1])
    m = FakeMachine()
    m.other = 2.0
    read = []
    tuner = ThreadTuner(fixed=2, cores=2, read=lambda: read.append(1) or m.read(), clock=lambda: m.t)
    m.advance(5.0)
    assert tuner.update() == 2 and torch.get_num_threads() == 2 and not read  # never reads the machine
    threads.pin_threads(1)
    m.advance(5.0)
    assert ThreadTuner(read=m.read, clock=lambda: m.t).update() == 1 and not read


def test_no_proc_stat_keeps_every_core(monkeypatch):
    monkeypatch.setattr(threads, "_core_ids", lambda: [0, 1])
    assert ThreadTuner(read=lambda: None).update() == 2


def test_real_counters_read_on_linux():
    if not os.path.exists("/proc/stat"):
        pytest.skip("no /proc/stat here")
    a = read_cpu(range(os.cpu_count() or 1))
    assert a is not None and 0 < a.busy <= a.total and a.own_s > 0
    tuner = ThreadTuner(probe_s=0.05)  # the real machine: some count between 1 and every core
    assert 1 <= tuner.update() <= threads.usable_cores() and 0.0 <= tuner.other <= threads.usable_cores()


def test_evaluation_flights_choose_threads_the_same_way(monkeypatch):
    """`evaluation.fly` asks a `ThreadTuner` during the flight: on a machine others fill, one thread."""
    from helpers import random_city

    from taichi_city.config import ACTIONS, EnvConfig, obs_dim
    from taichi_city.env import InspectionEnv
    from taichi_city.rl import evaluation
    from taichi_city.rl.agent import Agent

    monkeypatch.setattr(threads, "_core_ids", lambda: [0, 1])
    m = FakeMachine()
    m.other, m.ours = 2.0, 0.0
    made = []

    def fake_tuner(**kw):  # re-reads at every step: a random policy's flight may end after one step
        kw["interval_s"] = 0.0
        made.append(ThreadTuner(read=m.read, clock=lambda: m.advance(0.5) or m.t, sleep=m.advance, **kw))
        return made[-1]

    monkeypatch.setattr(evaluation, "ThreadTuner", fake_tuner)
    torch.set_num_threads(2)
    torch.manual_seed(0)
    cfg = EnvConfig(max_steps=12)
    env = InspectionEnv(random_city(3, n_buildings=2), 2, cfg=cfg)
    evaluation.fly(Agent(obs_dim(cfg), len(ACTIONS), 8, 1).eval(), env)
    assert len(made) == 1 and made[0].current == 1 and torch.get_num_threads() == 1


def test_omp_num_threads_pins_the_count(monkeypatch):
    import torch

    from taichi_city.threads import ThreadTuner, env_threads

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert env_threads() == 1
    before = torch.get_num_threads()
    try:
        tuner = ThreadTuner(0, cores=2, read=lambda: None, sleep=lambda s: None)
        assert tuner.fixed == 1 and tuner.update() == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    monkeypatch.setenv("OMP_NUM_THREADS", "many")
    assert env_threads() == 0
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert env_threads() == 0
