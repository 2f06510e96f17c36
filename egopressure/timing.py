"""Wall-clock timers of a stage's phases: the hot-spot breakdown that the
stages write into their metrics (`seconds_<phase>`) and that
`benchmarks/annotate.py` prints."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field


@dataclass
class Timer:
    """Wall-clock seconds spent per named phase (phases may nest; each is timed on its own).
    Thread-safe: phases timed in several threads at once add up their seconds (so a phase may
    exceed the wall time)."""

    seconds: dict[str, float] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add(self, name: str, dt: float) -> None:
        with self._lock:
            self.seconds[name] = self.seconds.get(name, 0.0) + dt

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the `with` block into `name`."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def metrics(self, prefix: str = "seconds_") -> dict[str, float]:
        """{`prefix` + phase: seconds} (for a stage's metrics)."""
        return {prefix + k: float(v) for k, v in sorted(self.seconds.items())}


__all__ = ["Timer"]
