"""A recording solved with every pose method, cycle by cycle (the report's data).

One `Pipeline` (the live service's) assembles the cycles from the recorded
arrivals, on the recorded host times as `replay` does; each cycle is then
solved by one `PoseEngine` per method, each engine forced to its method (their
own pipelines, so each keeps its own per-object priors), except the
three-point method, whose equations are solved directly (`ThreePointPriors`
says why and from which initial value). Tracking is switched off: the report
compares measurement principles cycle by cycle, as the seed paper does
(Figs. 5-8), not a filter. Solving runs on the caller's thread
(this is a batch job); the recording is read by `drivers.replay.ReplayTransport`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.replay import ReplayTransport
from wmps_acq.assembler import CycleFrame
from wmps_acq.config import ServiceConfig
from wmps_acq.engine.cycle_planes import planes_from_cycle
from wmps_acq.engine.pose_engine import PoseEngine
from wmps_acq.errors import RecordingError
from wmps_acq.geometry import FloatArray
from wmps_acq.payloads import rotation_fields
from wmps_acq.service.pipeline import Pipeline
from wmps_acq.solvers import PoseSolution, solve_pose

#: The methods every report compares (seed paper's three, and the project's all-planes).
METHODS = ("conventional", "three_point", "six_point", "all_planes")

#: Called with (fraction of the file read 0..1, cycles solved) now and then.
ProgressHook = Callable[[float, int], None]


@dataclass(frozen=True)
class PoseRow:
    """One determined pose: cycle, time (s, object's processor clock), position (mm),
    [omega, phi, kappa] (deg, service-contract convention) and planes used."""

    cycle: int
    t_s: float
    position_mm: tuple[float, float, float]
    opk_deg: tuple[float, float, float]
    n_planes: int


@dataclass(frozen=True)
class CycleVisibility:
    """Which (receiver index, transmitter) pairs delivered a valid plane in one cycle."""

    cycle: int
    t_s: float
    pairs: frozenset[tuple[int, int]]


@dataclass
class ObjectRuns:
    """Everything the report needs about one object."""

    name: str
    receivers: tuple[str, ...]
    reference_processor: int
    poses: dict[str, list[PoseRow]] = field(default_factory=dict)
    cycles: list[CycleVisibility] = field(default_factory=list)

    def transmitters(self) -> list[int]:
        """Transmitter ids seen in any cycle, ascending."""
        return sorted({tx for c in self.cycles for _, tx in c.pairs})


@dataclass(frozen=True)
class SolvedRecording:
    """Per object: the poses of each method and the per-cycle visibility."""

    methods: tuple[str, ...]
    objects: dict[str, ObjectRuns]
    frames: int
    #: What was skipped of the recording as damaged (or why reading stopped), or None.
    damage: str | None = None


def method_config(config: ServiceConfig, method: str) -> ServiceConfig:
    """``config`` with ``method`` forced and tracking off."""
    return config.model_copy(
        update={
            "solver": config.solver.model_copy(update={"method": method}),
            "tracking": config.tracking.model_copy(update={"enabled": False}),
        }
    )


def solve_recording(
    config: ServiceConfig,
    path: str | Path,
    methods: Sequence[str] = METHODS,
    progress: ProgressHook | None = None,
) -> SolvedRecording:
    """Read ``path`` and solve every cycle of every configured object with each method."""
    path = Path(path)
    try:
        size = max(1, path.stat().st_size)
    except OSError as exc:
        raise RecordingError(f"cannot read recording {path}: {exc}") from exc
    return asyncio.run(_solve(config, path, size, tuple(methods), progress))


async def _solve(
    config: ServiceConfig,
    path: Path,
    size: int,
    methods: tuple[str, ...],
    progress: ProgressHook | None,
) -> SolvedRecording:
    # recorded host times: no t_unix (`Pipeline`)
    assembly = Pipeline(method_config(config, "auto"), "report", live_host_times=False)
    solvers = {
        m: Pipeline(method_config(config, m), "report", live_host_times=False) for m in methods
    }
    objects = {
        o.name: ObjectRuns(
            o.name,
            tuple(f"{r.processor}:{r.channel}" for r in o.receivers),
            o.receivers[0].processor,
            {m: [] for m in methods},
        )
        for o in config.objects
    }
    priors = ThreePointPriors()
    read = 0
    transport = ReplayTransport(path, speed=0.0)
    async with transport:
        async for arrival in transport:
            read += sum(13 + len(f) for f in arrival.frames)  # record bytes (approximate)
            _add(assembly.ingest(arrival), objects, solvers, priors)
            if progress is not None:
                progress(min(1.0, read / size), _cycles(objects))
    _add(assembly.flush(), objects, solvers, priors)
    if progress is not None:
        progress(1.0, _cycles(objects))
    return SolvedRecording(methods, objects, transport.frames, transport.error)


def _cycles(objects: dict[str, ObjectRuns]) -> int:
    return sum(len(o.cycles) for o in objects.values())


def _add(
    cycles: list[CycleFrame],
    objects: dict[str, ObjectRuns],
    solvers: dict[str, Pipeline],
    priors: ThreePointPriors,
) -> None:
    for cycle in cycles:
        runs = objects.get(cycle.object)
        if runs is None or cycle.kind != "object":
            continue  # points have no orientation to compare
        valid = cycle.valid1 | cycle.valid2
        pairs = frozenset(
            zip(cycle.receiver[valid].tolist(), cycle.transmitter[valid].tolist(), strict=True)
        )
        runs.cycles.append(CycleVisibility(cycle.index, _cycle_time(cycle), pairs))
        solved: dict[str, PoseSolution] = {}
        for method, pipeline in solvers.items():
            solution = (
                _solve_three_point(pipeline.engine, cycle, priors)
                if method == "three_point"
                else pipeline.engine.solve_object(cycle.object, cycle.index, cycle).solution
            )
            if isinstance(solution, PoseSolution):
                solved[method] = solution
                runs.poses[method].append(_row(cycle.index, solution))
        seed = next((solved[m] for m in SEED_METHODS if m in solved), None)
        if seed is not None:
            priors.seed[cycle.object] = (cycle.index, seed)


#: Whose pose of an earlier cycle may start the three-point method, first found first.
SEED_METHODS = ("conventional", "six_point", "all_planes")


@dataclass
class ThreePointPriors:
    """Initial values of the three-point method per object, as (cycle index, pose).

    Eqs. 6-7 start from a previous pose (seed paper Sec. 3.2: the points the
    conventional method measured just before the occlusion, then the method's
    own results). ``seed`` is the latest pose of another method, ``own`` the
    method's own latest; the newer one starts the next cycle (own on a tie).
    """

    seed: dict[str, tuple[int, PoseSolution]] = field(default_factory=dict)
    own: dict[str, tuple[int, PoseSolution]] = field(default_factory=dict)

    def prior(self, name: str, t_s: float, max_age_s: float) -> PoseSolution | None:
        """The initial value for a cycle at ``t_s``; None if the newest is older than
        ``max_age_s`` (object clock), as the engine forgets stale priors."""
        found = [c for c in (self.own.get(name), self.seed.get(name)) if c is not None]
        if not found:
            return None
        _, pose = max(found, key=lambda c: c[0])
        return pose if abs(t_s - pose.t_s) <= max_age_s else None


def _solve_three_point(
    engine: PoseEngine, cycle: CycleFrame, priors: ThreePointPriors
) -> PoseSolution | None:
    """The three-point equations themselves on one cycle.

    The engine's ``three_point`` mode runs the paper's whole occlusion procedure
    (the conventional method while it applies, then three-point), which would
    compare the conventional method with itself; the report wants the method.
    """
    planes, _ = planes_from_cycle(
        cycle, engine.transmitters, engine.sigma_theta_rad, engine.period_jitter
    )
    if len(planes) == 0:
        return None
    prior = priors.prior(cycle.object, float(np.mean(planes.time_s)), engine.prior_max_age_s)
    solution = solve_pose(
        planes, engine.objects[cycle.object].receivers_obj_mm, method="three_point", prior=prior
    )
    if not isinstance(solution, PoseSolution):
        return None
    priors.own[cycle.object] = (cycle.index, solution)
    return solution


def _cycle_time(cycle: CycleFrame) -> float:
    if cycle.n_sweeps:
        return float(np.mean(cycle.t_sync_s))
    return float(cycle.t_start_s)


def _row(index: int, s: PoseSolution) -> PoseRow:
    _, opk = rotation_fields(np.asarray(s.R_obj2glob, dtype=np.float64))
    T: FloatArray = np.asarray(s.T_obj2glob_mm, dtype=np.float64)
    return PoseRow(
        index,
        float(s.t_s),
        (float(T[0]), float(T[1]), float(T[2])),
        (float(opk[0]), float(opk[1]), float(opk[2])),
        int(s.n_planes),
    )
