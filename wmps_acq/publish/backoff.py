"""Capped, jittered exponential backoff between reconnection attempts, and the outage
they belong to.

Pure logic with an injectable random source, so the schedule is testable
without waiting. Jitter spreads the reconnects of many services after a broker
restart ("thundering herd"); the cap bounds the time to notice a broker that
came back.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal


@dataclass(slots=True)
class Outage:
    """One outage of a broker connection (the publisher's or a subscriber's): since when,
    and what of it was logged (each once per outage: a connection that drops again soon
    after it was made belongs to the same outage)."""

    since: float
    restored_logged: bool = False
    drop_logged: bool = False


def restored_after(outage: Outage | None, now: float) -> float | None:
    """How long ``outage`` lasted, the first time a connection restores it (to log once);
    None when there was none or it was said before."""
    if outage is None or outage.restored_logged:
        return None
    outage.restored_logged = True
    return now - outage.since


class Backoff:
    """Delays min_s, 2 min_s, 4 min_s, ... capped at max_s, each scaled by U(0.5, 1].

    `next_delay()` gives the wait before the next attempt (s); `reset()` after
    a successful connection starts the schedule again from min_s.
    """

    def __init__(
        self,
        min_s: float,
        max_s: float,
        *,
        uniform: Callable[[float, float], float] = random.uniform,
    ) -> None:
        if not 0.0 < min_s <= max_s:
            msg = f"need 0 < min_s <= max_s, got min_s={min_s}, max_s={max_s}"
            raise ValueError(msg)
        self.min_s = min_s
        self.max_s = max_s
        self._uniform = uniform
        self.failures = 0

    def next_delay(self) -> float:
        """Count one more failure and return how long to wait before retrying (s)."""
        # min(.., 60) keeps 2**n finite after days of failures; the cap applies anyway.
        base = min(self.max_s, self.min_s * 2.0 ** min(self.failures, 60))
        self.failures += 1
        return base * self._uniform(0.5, 1.0)

    def reset(self) -> None:
        """A connection succeeded: the next failure waits min_s (jittered) again."""
        self.failures = 0


#: A connection that held this long ends an outage (the backoff starts over); one dropped
#: sooner (another client took the client id over, a broker limit) belongs to the outage.
STABLE_CONNECTION_S = 5.0

#: What a lost connection is worth logging: the start of an outage, the outage's first
#: connection that dropped soon after it was made, or nothing new.
LossNews = Literal["lost", "dropped", None]


def after_loss(
    outage: Outage | None, up_since: float | None, now: float, backoff: Backoff
) -> tuple[Outage, LossNews]:
    """The outage a lost (or refused) connection belongs to, and what of it to log.

    ``up_since``: when the lost connection was made (None: none was made). Only one
    that held `STABLE_CONNECTION_S` ends the outage and restarts the backoff: starting
    over at every accepted connection flapped at the shortest delay when the broker
    kept dropping it, logging each time.
    """
    if up_since is not None and now - up_since >= STABLE_CONNECTION_S:
        outage = None
        backoff.reset()
    if outage is None:
        return Outage(now), "lost"
    if up_since is not None and not outage.drop_logged:
        outage.drop_logged = True
        return outage, "dropped"
    return outage, None
