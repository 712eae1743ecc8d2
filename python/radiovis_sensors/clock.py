"""Timestamps for RADIOVIS_RSSI and RADIOVIS_DETECTION `time_usec`.

The service does not need the sender's clock to agree with its own: per sender (the camera,
each radio receiver) it maps stamps onto its own clock with the smallest observed
`arrival - stamp` (src/service/tracker.rs `ClockMap`). What it needs is a clock that only
goes forward at the rate of real time: a monotonic one. A wall clock (time.time()) can jump
when NTP or GPS sets it; the service then drops stamps that went back (`reordered`) or far
ahead (`future_timestamp`) until a few consistent samples re-anchor it (src/service/gate.rs).
Stamps of one stream must also differ from one another: an equal stamp is a `duplicate`.
"""
from __future__ import annotations

import threading
import time


class MonotonicClock:
    """Microseconds of `time.monotonic_ns()`, strictly increasing from one `now_usec()` to the
    next (two calls within the same microsecond give consecutive values).

    origin="boot" (default): the monotonic clock's own origin, which on Linux is the boot
    (CLOCK_MONOTONIC), so a restarted sender script goes on from where it was and the service
    sees no clock restart. origin="created": microseconds since this object was created.
    """

    def __init__(self, origin: str = "boot"):
        if origin not in ("boot", "created"):
            raise ValueError(f"origin must be 'boot' or 'created', not {origin!r}")
        self.origin = origin
        self._zero_ns = time.monotonic_ns() if origin == "created" else 0
        self._last = -1
        self._lock = threading.Lock()

    def from_monotonic(self, t_s: float) -> int:
        """This clock's microseconds at a `time.monotonic()` reading `t_s` (e.g. taken when a
        frame was captured). Not forced to increase."""
        return max(0, int(round(t_s * 1e6 - self._zero_ns / 1000)))

    def from_monotonic_ns(self, t_ns: int) -> int:
        """This clock's microseconds at a `time.monotonic_ns()` reading."""
        return max(0, (t_ns - self._zero_ns) // 1000)

    def now_usec(self) -> int:
        """Now, microseconds; larger than every earlier `now_usec()` of this clock."""
        t = self.from_monotonic_ns(time.monotonic_ns())
        with self._lock:
            if t <= self._last:
                t = self._last + 1
            self._last = t
            return t

    __call__ = now_usec

    def __repr__(self) -> str:
        return f"MonotonicClock(origin={self.origin!r})"
