"""CPU thread policy for training and evaluation that holds on a busy machine.

Two things make torch's default (one OpenMP thread per core, threads that spin while they wait) collapse
when another process holds a core: a spinning thread burns the time slice its sibling needs, and a
parallel region waits for its slowest thread, which now shares a core. So:

- `configure_openmp()` makes waiting threads yield soon (`GOMP_SPINCOUNT`, `OMP_WAIT_POLICY`) unless
  the user set them. It must run before torch is imported: libgomp reads them when it loads.
- `ThreadTuner` gives torch one intra-op thread per core that other processes leave free. It reads the
  kernel's counters (`/proc/stat`: the busy time of the cores we may use) and subtracts this process's
  own CPU time; what is left is the cores others keep busy. Reading costs microseconds, so it follows
  the machine every second at no cost to training. The earlier tuner timed whole iterations at each
  count instead; on a busy machine each trial at the wrong count cost about three ordinary iterations
  (README, Training speed), and it could only learn what a count was worth by running at it.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Callable, Iterable

SPINCOUNT = "10000"
"""GOMP_SPINCOUNT: spins before a waiting OpenMP thread sleeps (libgomp's default is 300,000 when
OMP_WAIT_POLICY is unset); about 10 us, long enough to bridge the gaps between the network's kernels."""

DROP_ABOVE = 0.5
"""Give up a thread when the others' load leaves less than `threads - DROP_ABOVE` cores free: a thread
whose core is shared holds every parallel region up for its half time slices."""
RISE_BELOW = 0.35
"""Take one more thread only when the cores free exceed `threads + 1 - RISE_BELOW`: the gap to
`DROP_ABOVE` keeps a count from flipping when the others' load sits near half a core (their measured
share also shrinks a little while we run more threads beside them)."""

_pinned = 0  # the count an entry point pinned with `pin_threads` (0: none)


def configure_openmp() -> None:
    """Short spinning for OpenMP threads, unless the user chose otherwise (call before `import torch`)."""
    if "OMP_WAIT_POLICY" not in os.environ:
        os.environ.setdefault("GOMP_SPINCOUNT", SPINCOUNT)


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, so `taskset` and containers are respected)."""
    return len(_core_ids())


def _core_ids() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0)) or [0]
    except AttributeError:  # not on Linux
        return list(range(max(1, os.cpu_count() or 1)))


def pin_threads(n: int) -> None:
    """Fix torch's thread count at `n` for this process (`--threads N`): every `ThreadTuner` made with
    `fixed=0` afterwards keeps it, so a run is reproducible bit for bit (float sums depend on the count)."""
    import torch

    global _pinned
    _pinned = n
    torch.set_num_threads(n)


def env_threads() -> int:
    """The thread count `OMP_NUM_THREADS` asks for (0 when unset or not a positive whole number). Set by the
    user, or by torchrun (1 per process unless the user set it), it pins the count like `--threads`."""
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        return 0
    return max(n, 0)


@dataclass(frozen=True)
class CpuReading:
    """The kernel's CPU counters at one moment."""

    busy: int
    """jiffies the cores we may use spent on any work (user, nice, system, irq, softirq, steal)"""
    total: int
    """all jiffies of those cores (busy, idle and iowait)"""
    own_s: float
    """this process's CPU seconds, every thread, children excluded"""


def read_cpu(cores: Iterable[int], stat_text: str | None = None, own_s: float | None = None) -> CpuReading | None:
    """The counters of `cores` from `/proc/stat` (or `stat_text`), None where there is no such file."""
    if stat_text is None:
        try:
            with open("/proc/stat") as f:
                stat_text = f.read()
        except OSError:
            return None
    if own_s is None:
        t = os.times()
        own_s = t.user + t.system
    wanted = {f"cpu{c}" for c in cores}
    busy = total = 0
    for line in stat_text.splitlines():
        name, *values = line.split() or [""]
        if name in wanted:
            # user nice system idle iowait irq softirq steal (guest time is already inside user)
            user, nice, system, idle, iowait, irq, softirq, steal = (int(v) for v in (values + ["0"] * 8)[:8])
            busy += user + nice + system + irq + softirq + steal
            total += user + nice + system + idle + iowait + irq + softirq + steal
    return CpuReading(busy, total, own_s) if total else None


def other_load(a: CpuReading, b: CpuReading, n_cores: int, hz: float) -> float:
    """Cores that other processes kept busy on average between readings `a` and `b` (0 if no time passed)."""
    per_core = (b.total - a.total) / n_cores  # elapsed jiffies
    if per_core <= 0:
        return 0.0
    others = (b.busy - a.busy) - (b.own_s - a.own_s) * hz
    return min(float(n_cores), max(0.0, others / per_core))


def next_count(current: int, free: float, limit: int) -> int:
    """The thread count for `free` cores (a float), changed from `current` only past the margins."""
    if free < current - DROP_ABOVE:
        current = int(free + DROP_ABOVE)
    elif free > current + 1 - RISE_BELOW:
        current = int(free + RISE_BELOW)
    return max(1, min(limit, current))


class ThreadTuner:
    """Sets torch's thread count to the cores other processes leave free; `fixed` > 0 (or an earlier
    `pin_threads`) pins it instead. Call `update()` often (every iteration or step): it reads the counters
    at most every `interval_s` seconds."""

    def __init__(self, fixed: int = 0, cores: int | None = None, interval_s: float = 1.0, probe_s: float = 0.2,
                 read: Callable[[], CpuReading | None] | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        """`cores`: most threads to use (this process's share, e.g. under torchrun); the free cores are
        counted over every core we may run on. `probe_s`: a first reading taken while this process idles,
        so the first iterations already run at the right count. `read`, `clock`, `sleep`: for tests."""
        import torch

        self._torch = torch
        ids = _core_ids()
        self.machine = len(ids)
        self.limit = max(1, min(cores or self.machine, self.machine))
        self.fixed = fixed if fixed > 0 else (_pinned or env_threads())
        self.interval_s, self._clock = interval_s, clock
        self._read = read or (lambda: read_cpu(ids))
        self._hz = float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0
        self.other = 0.0  # cores busy with others' work in the latest interval
        self._last = None if self.fixed else self._read()
        self._last_t = clock()
        self.current = self.fixed or self.limit
        if self._last is not None and probe_s > 0:
            sleep(probe_s)
            self._measure()
        self._apply()

    def update(self) -> int:
        """Re-read the machine if `interval_s` has passed and set the count; returns it."""
        if not self.fixed and self._last is not None and self._clock() - self._last_t >= self.interval_s:
            self._measure()
            self._apply()
        return self.current

    def _measure(self) -> None:
        now = self._read()
        if now is None:
            return
        self.other = other_load(self._last, now, self.machine, self._hz)
        self._last, self._last_t = now, self._clock()
        self.current = next_count(self.current, self.machine - self.other, self.limit)

    def _apply(self) -> None:
        if self._torch.get_num_threads() != self.current:
            self._torch.set_num_threads(self.current)
