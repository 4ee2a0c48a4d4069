"""Failures of the service's stages: counted always, logged once per kind.

A stage that fails (a bug met by one arrival, a solve that raised, a health
report that could not be composed) must not stop acquisition, and must not
flood the journal either: the same fault met by every arrival of a 100,000
sweeps/s input would write a traceback per arrival. So each kind of fault
(stage and exception type) is logged once, with its traceback, and every
occurrence is counted: the count goes out in every health report
(``engine.stage_errors``), where a fault that keeps recurring shows.
"""

from __future__ import annotations

import logging
from collections import Counter

log = logging.getLogger("wmps_acq.service")


class StageFaults:
    """The failures of a service's stages, by stage."""

    def __init__(self) -> None:
        self.by_stage: Counter[str] = Counter()
        self._logged: set[tuple[str, type[BaseException]]] = set()

    @property
    def total(self) -> int:
        """Failures of every stage so far."""
        return self.by_stage.total()

    def record(self, stage: str, what: str, exc: Exception) -> None:
        """Count a failure of ``stage`` (``what``: what could not be done); log it if it is
        the first of its kind."""
        self.by_stage[stage] += 1
        kind = (stage, type(exc))
        if kind in self._logged:
            return
        self._logged.add(kind)
        log.error(
            "%s: %s (further %s here are counted in health engine.stage_errors, not logged)",
            stage,
            what,
            type(exc).__name__,
            exc_info=exc,
        )
