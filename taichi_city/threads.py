"""CPU thread policy for training and evaluation that holds on a busy machine.

Two things make torch's default (one OpenMP thread per core, threads that spin while they wait) collapse
when another process holds a core: a spinning thread burns the time slice its sibling needs, and a
parallel region waits for its slowest thread, which now shares a core. So:

- `configure_openmp()` makes waiting threads yield soon (`GOMP_SPINCOUNT`, `OMP_WAIT_POLICY`) unless
  the user set them. It must run before torch is imported: libgomp reads them when it loads.
- `ThreadTuner` picks torch's intra-op thread count from what the machine gives now: it times the
  update with each candidate count (1 and every core we may use), keeps the fastest, and measures
  again every `recheck` iterations, since other processes come and go. A re-check costs at most one
  iteration at a worse count, so training stays close to the best count and never far below one thread.
"""

from __future__ import annotations

import os

SPINCOUNT = "10000"
"""GOMP_SPINCOUNT: spins before a waiting OpenMP thread sleeps (libgomp's default is 300,000 when
OMP_WAIT_POLICY is unset); about 10 us, long enough to bridge the gaps between the network's kernels."""


def configure_openmp() -> None:
    """Short spinning for OpenMP threads, unless the user chose otherwise (call before `import torch`)."""
    if "OMP_WAIT_POLICY" not in os.environ:
        os.environ.setdefault("GOMP_SPINCOUNT", SPINCOUNT)


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, so `taskset` and containers are respected)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class ThreadTuner:
    """Chooses torch's thread count from measured update times; `fixed` > 0 pins it instead."""

    def __init__(self, fixed: int = 0, cores: int | None = None, recheck: int = 25, trials: int = 1, warmup: int = 1):
        import torch

        self._torch = torch
        cores = max(1, cores or usable_cores())
        self.candidates = [fixed] if fixed > 0 else sorted({1, cores})
        self.recheck, self.trials = recheck, trials
        self.seconds: dict[int, float] = {}  # latest seconds per sample for each count
        self.current = self.candidates[-1]
        self._queue: list[int] = [c for c in self.candidates for _ in range(trials)] if len(self.candidates) > 1 else []
        self._iteration = 0
        self._warmup = warmup  # first iterations (allocation, compilation) are not timed
        self._apply(self._queue[0] if self._queue else self.current)

    def _apply(self, n: int) -> None:
        self.current = n
        if self._torch.get_num_threads() != n:
            self._torch.set_num_threads(n)

    @property
    def best(self) -> int:
        return min(self.seconds, key=self.seconds.get) if self.seconds else self.current

    def record(self, seconds: float, samples: int) -> None:
        """One iteration's timed work at the current thread count; sets the count for the next one."""
        if len(self.candidates) == 1:
            return
        if self._warmup > 0:
            self._warmup -= 1
            return
        self._iteration += 1
        self.seconds[self.current] = seconds / max(samples, 1)
        if self._queue:
            self._queue.pop(0)
        if not self._queue and self._iteration % self.recheck == 0:
            # measure the others again; the best is measured on every ordinary iteration anyway
            self._queue = [c for c in self.candidates if c != self.best]
        self._apply(self._queue[0] if self._queue else self.best)
