"""How loaded detection is: requests waiting and running, and the recent time per
detection, so that ``Retry-After`` and the load-aware readiness tell the truth."""

from __future__ import annotations

import math
import threading


class DetectionLoad:
    """Counts of waiting and running detections and a moving average of their duration
    (thread-safe). ``slots`` detections run at once."""

    def __init__(self, slots: int, initial_seconds: float = 3.0, smoothing: float = 0.2):
        self.slots = slots
        self.waiting = 0
        self.running = 0
        self.seconds = initial_seconds  # exponential moving average of a detection's time
        self._smoothing = smoothing
        self._lock = threading.Lock()

    def queued(self) -> None:
        with self._lock:
            self.waiting += 1

    def started(self) -> None:
        with self._lock:
            self.waiting -= 1
            self.running += 1

    def gave_up(self) -> None:
        with self._lock:
            self.waiting -= 1

    def finished(self, seconds: float | None) -> None:
        with self._lock:
            self.running -= 1
            if seconds is not None and math.isfinite(seconds):
                self.seconds += self._smoothing * (seconds - self.seconds)

    def expected_wait(self) -> float:
        """Seconds a detection arriving now would wait for a slot: every slot busy, and the
        requests ahead of it served ``slots`` at a time."""
        with self._lock:
            ahead = self.waiting + self.running - self.slots + 1
            if ahead <= 0:
                return 0.0
            return math.ceil(ahead / self.slots) * self.seconds

    def snapshot(self) -> dict:
        with self._lock:
            return {"waiting": self.waiting, "running": self.running, "slots": self.slots,
                    "seconds_per_detection": round(self.seconds, 3)}
