"""The synchronous core of the service: arrivals in, pose and point payloads out.

Live (`run`) and offline (`replay`) feed the same `Pipeline`, so they give the
same poses: the assembler's deadlines run on the host receive times carried by
each arrival (recorded times on replay), and before an arrival is fed, every
cycle whose deadline passed by its receive time is closed. The pipeline has
two halves with one owner each: `ingest`/`tick` (cheap, on the event loop) and
`solve` (numerical, on the solver thread); nothing is shared between them but
the `CycleFrame` values handed over.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from drivers.base import Arrival
from wmps_acq.assembler import AssemblerConfig, CycleFrame, FrameAssembler
from wmps_acq.config import ServiceConfig
from wmps_acq.engine.pose_engine import ObjectModel, PoseEngine
from wmps_acq.payloads import PointPayload, PosePayload
from wmps_acq.service.payload_builder import PayloadBuilder

ARCSEC = np.pi / (180.0 * 3600.0)


@dataclass(frozen=True)
class Published:
    """Payloads one batch of cycles gave, in cycle order."""

    poses: list[PosePayload]
    points: list[PointPayload]


def assembler_config(config: ServiceConfig) -> AssemblerConfig:
    """The assembler's view of a service configuration."""
    return AssemblerConfig(
        objects={o.name: [(r.processor, r.channel) for r in o.receivers] for o in config.objects},
        points={p.name: (p.processor, p.channel) for p in config.points},
        tick_hz={p.id: p.tick_hz for p in config.processors if p.tick_hz is not None},
        deadline_s=config.assembler.deadline_ms / 1000.0,
        transmitters=frozenset(t.id for t in config.transmitters),
    )


def object_models(config: ServiceConfig) -> list[ObjectModel]:
    """The configured rigid bodies as the pose engine needs them."""
    return [
        ObjectModel(
            name=o.name,
            receivers_obj_mm=np.array([r.position_mm for r in o.receivers], dtype=np.float64),
            receiver_ids=tuple(f"{r.processor}:{r.channel}" for r in o.receivers),
        )
        for o in config.objects
    ]


class Pipeline:
    """Arrivals -> cycles (`ingest`, `tick`) and cycles -> payloads (`solve`)."""

    def __init__(
        self,
        config: ServiceConfig,
        run_id: str,
        first_seq: Mapping[str, int] | None = None,
        *,
        live_host_times: bool,
    ) -> None:
        """``first_seq``: where the payloads' numbering starts (`PayloadBuilder`).

        ``live_host_times``: the arrivals' host times are this machine's
        ``time.monotonic()`` now (`run`, and its solver workers), so the cycles' host-clock
        mappings give payloads a ``t_unix``; False for recorded ones (`replay`, `report`:
        another run's, maybe another machine's, monotonic clock), whose payloads have none.
        """
        self.live_host_times = live_host_times
        self.assembler = FrameAssembler(assembler_config(config))
        objects = object_models(config)
        self.engine = PoseEngine(
            config.transmitter_array(),
            objects,
            method=config.solver.method,
            sigma_theta_rad=config.solver.sigma_theta_arcsec * ARCSEC,
            robust=config.solver.robust,
            period_jitter=config.solver.period_jitter,
            tracking=config.tracking,
        )
        self.builder = PayloadBuilder(
            run_id, {o.name: o.receiver_ids for o in objects}, first_seq
        )
        self.sweeps = 0

    # ------------------------------------------------------------ event-loop half
    def ingest(self, arrival: Arrival) -> list[CycleFrame]:
        """Feed one arrival; returns the cycles it closed (deadline or completeness)."""
        host = arrival.host_time_s
        closed = self.assembler.poll(host)
        before = self.assembler.sweeps_in
        closed += self.assembler.feed_messages(arrival.messages, host)
        self.sweeps += self.assembler.sweeps_in - before
        return closed

    def tick(self, host_time_s: float) -> list[CycleFrame]:
        """Close the cycles whose deadline passed by ``host_time_s``."""
        return self.assembler.poll(host_time_s)

    def flush(self) -> list[CycleFrame]:
        """Close every open cycle (end of a replay, shutdown)."""
        return self.assembler.poll(float("inf"))

    # ------------------------------------------------------------ solver half
    def solve(self, cycles: Iterable[CycleFrame]) -> Published:
        """Solve cycles in order; only determined poses and points become payloads."""
        poses: list[PosePayload] = []
        points: list[PointPayload] = []
        for cycle in cycles:
            host_clock = cycle.host_clock if self.live_host_times else None
            if cycle.kind == "point":
                point = self.builder.point(
                    self.engine.locate(cycle.object, cycle.index, cycle), host_clock
                )
                if point is not None:
                    points.append(point)
            else:
                pose = self.builder.pose(
                    self.engine.solve_object(cycle.object, cycle.index, cycle), host_clock
                )
                if pose is not None:
                    poses.append(pose)
        return Published(poses, points)
