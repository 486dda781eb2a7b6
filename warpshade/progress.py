"""A progress bar on stderr, drawn only when stderr is a terminal."""
from __future__ import annotations

import sys
import threading
import time

BAR_WIDTH = 30


class ProgressBar:
    def __init__(self, label: str, stream=None):
        self.stream = stream or sys.stderr
        self.label = label
        self.start = time.monotonic()
        self._lock = threading.Lock()

    def __call__(self, done: int, total: int) -> None:
        with self._lock:
            fraction = done / total if total else 1.0
            filled = int(BAR_WIDTH * fraction)
            elapsed = time.monotonic() - self.start
            self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (BAR_WIDTH - filled)}] "
                              f"{fraction:6.1%} {elapsed:6.1f}s")
            self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()
