"""The restart budget both supervisors keep (the launcher for its services, `deploy.router` for
its router): a process may die and be restarted, but one that dies again after RESTARTS
restarts within WINDOW_S cannot stay up, and its supervisor gives up (docs/faults.md)."""

from __future__ import annotations

import time
from collections import deque

RESTARTS, WINDOW_S = 3, 60.0


class Budget:
    """Restarts of one process within the last WINDOW_S."""

    def __init__(self, restarts: int = RESTARTS, window_s: float = WINDOW_S):
        self.restarts, self.window_s = restarts, window_s
        self.recent: deque[float] = deque()
        self.total = 0

    def spend(self, now: float | None = None) -> bool:
        """One more restart, if the budget has it (and then it is counted)."""
        now = time.monotonic() if now is None else now
        while self.recent and now - self.recent[0] > self.window_s:
            self.recent.popleft()
        if len(self.recent) >= self.restarts:
            return False
        self.recent.append(now)
        self.total += 1
        return True

    def why(self) -> str:
        return f"its {self.restarts + 1}th death within {self.window_s:.0f} s"
