"""`wmps-acq report`: every method's deviations from truth or the conventional method, figures.

The recording is the emulator playing the seed paper's first robot location
(1 s clear, then 0.8 s behind the board), written straight into a recording
file; the truth file is the emulator's. The table is checked against
deviations computed here from the emulator's own `Truth` object (not the truth
file the command reads, nor its clock inversion), the figures for size and
content.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from scipy.spatial.transform import Rotation

from simulator import Emulator, Scenario, write_truth_jsonl
from simulator.outputs import RecordingSink
from simulator.service_config import service_config_toml
from tests.service_harness import SCENARIOS
from wmps_acq.cli import main
from wmps_acq.config import load_config
from wmps_acq.report import (
    METHODS,
    PlottingUnavailableError,
    load_truth,
    solve_recording,
    visibility,
)
from wmps_acq.report.compute import AXES, against_method, summarize, wrap_deg
from wmps_acq.report.plots import pyplot
from wmps_acq.report.solve import ObjectRuns, PoseRow, ThreePointPriors
from wmps_acq.report.truth import ProcessorClock
from wmps_acq.solvers import PoseSolution

PLAYED_S = 1.8
BOARD_FROM_S = 1.0
#: The seed paper's stated accuracy of its three-point method (Sec. 4), mm and deg.
PAPER_MM, PAPER_DEG = 0.15, 0.1


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path, Emulator]:
    """(recording, configuration, truth file, emulator) of one emulated run."""
    base = tmp_path_factory.mktemp("report")
    scenario = Scenario.load(SCENARIOS / "liu2013.toml")
    emulator = Emulator(scenario)
    recording = base / "run.wmpsrec"
    sink = RecordingSink(str(recording), {"source": "test"})
    for datagram in emulator.datagrams(PLAYED_S):
        sink.send(datagram)
    sink.close()
    truth = base / "truth.jsonl"
    write_truth_jsonl(emulator.truth, truth, PLAYED_S)
    config = base / "service.toml"
    config.write_text(service_config_toml(scenario, [{"kind": "udp", "bind": "127.0.0.1:5005"}]))
    return recording, config, truth, emulator


def _table(outdir: Path, subset: str = "all") -> dict[tuple[str, str], dict[str, str]]:
    with (outdir / "deviations.csv").open() as file:
        return {(r["method"], r["axis"]): r for r in csv.DictReader(file) if r["subset"] == subset}


def _assert_nontrivial_png(path: Path) -> None:
    image = imread(path)
    assert image.shape[0] >= 400
    assert image.shape[1] >= 600
    gray = image[..., :3].mean(axis=2)
    assert gray.std() > 0.05, f"{path.name} looks blank"
    assert (gray < 0.5).mean() > 0.005, f"{path.name} has almost nothing drawn"


def test_report_against_truth_matches_independent_deviations(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording, config_path, truth_path, emulator = session
    out = tmp_path / "report"
    status = _report(recording, config_path, out, "--truth", str(truth_path))
    assert status == 0, capsys.readouterr().err
    assert "report: wrote" in capsys.readouterr().err  # progress on stderr

    pngs = [f"deviations-target-{m}.png" for m in METHODS]
    pngs += ["orientation-target.png", "position-target.png", "visibility-target.png"]
    for name in pngs:
        _assert_nontrivial_png(out / name)
    markdown = (out / "deviations.md").read_text()
    assert "## target: deviation from truth" in markdown

    # independent deviations: the emulator's exact truth at each pose's true instant
    solved = solve_recording(load_config(config_path), recording)
    runs = solved.objects["target"]
    table = _table(out)
    for method in METHODS:
        rows = runs.poses[method]
        assert rows, f"{method} gave no pose"
        d = np.array([_truth_deviation(r, emulator) for r in rows])
        for k, axis in enumerate(AXES):
            entry = table[(method, axis)]
            assert int(entry["n"]) == len(rows)
            assert float(entry["rms"]) == pytest.approx(np.sqrt(np.mean(d[:, k] ** 2)), abs=2e-5)
            assert float(entry["max_abs"]) == pytest.approx(np.abs(d[:, k]).max(), abs=2e-5)
        # a still target, 2 arcsec: single cycles inside the paper's stated accuracy
        # (0.15 mm / 0.1 deg); three_point's last, incomplete cycle is an outlier
        # (11 mm), so for it the typical cycle (median) only
        assert np.median(np.linalg.norm(d[:, :3], axis=1)) < PAPER_MM, method
        assert np.median(np.linalg.norm(d[:, 3:], axis=1)) < PAPER_DEG, method
        if method != "three_point":
            assert max(float(table[(method, a)]["rms"]) for a in AXES[:3]) < PAPER_MM, method
            assert max(float(table[(method, a)]["rms"]) for a in AXES[3:]) < PAPER_DEG, method
    # the target stands still throughout: every compared pose is in the "still" subset
    assert _table(out, "still") == {key: {**row, "subset": "still"} for key, row in table.items()}
    # behind the board no receiver is seen by both transmitters: conventional stops there
    t_conv = [emulator.truth.clock(1).true_time(r.t_s) for r in runs.poses["conventional"]]
    t_six = [emulator.truth.clock(1).true_time(r.t_s) for r in runs.poses["six_point"]]
    assert max(t_conv) < BOARD_FROM_S + 0.05 < max(t_six)


def _truth_deviation(row: PoseRow, emulator: Emulator) -> list[float]:
    R_true, T_true = emulator.truth.pose_at("target", emulator.truth.clock(1).true_time(row.t_s))
    opk_true = Rotation.from_matrix(R_true).as_euler("xyz", degrees=True)
    dpos = np.array(row.position_mm) - T_true
    dang = (np.array(row.opk_deg) - opk_true + 180.0) % 360.0 - 180.0
    return [*dpos, *dang]


def test_report_without_truth_compares_with_the_conventional_method(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path
) -> None:
    recording, config_path, _, _ = session
    out = tmp_path / "report"
    assert main(["report", str(recording), "--config", str(config_path), "-o", str(out)]) == 0
    table = _table(out)
    assert {m for m, _ in table} == {"three_point", "six_point", "all_planes"}
    assert {r["reference"] for r in table.values()} == {"conventional"}
    assert "deviation from conventional" in (out / "deviations.md").read_text()
    for name in ("deviations-target-six_point.png", "visibility-target.png"):
        _assert_nontrivial_png(out / name)
    # paired by cycle: only cycles the conventional method solved (before the board)
    solved = solve_recording(load_config(config_path), recording)
    n_conv = len(solved.objects["target"].poses["conventional"])
    assert 0 < int(table[("six_point", "x_mm")]["n"]) <= n_conv


def test_visibility_drops_behind_the_board(session: tuple[Path, Path, Path, Emulator]) -> None:
    recording, config_path, _, emulator = session
    runs = solve_recording(load_config(config_path), recording, methods=("all_planes",))
    vis = visibility(runs.objects["target"])
    assert len(vis.labels) == 12  # 6 receivers x 2 transmitters
    t_true = np.array([emulator.truth.clock(1).true_time(t) for t in vis.t_s])
    clear = vis.seen[:, t_true < BOARD_FROM_S - 0.1]
    behind = vis.seen[:, t_true > BOARD_FROM_S + 0.1]
    assert clear.all()
    assert behind.any(axis=0).all()
    # the board hides each receiver from one transmitter (seed paper Sec. 4)
    assert (behind.reshape(6, 2, -1).sum(axis=1) <= 1).mean() > 0.9


def test_missing_matplotlib_names_the_extra(
    monkeypatch: pytest.MonkeyPatch,
    session: tuple[Path, Path, Path, Emulator],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    with pytest.raises(PlottingUnavailableError, match=r"pip install 'wmps-acq\[plot\]'"):
        pyplot()
    recording, config_path, _, _ = session
    assert (
        main(["report", str(recording), "--config", str(config_path), "-o", str(tmp_path / "r")])
        == 1
    )
    assert "pip install 'wmps-acq[plot]'" in capsys.readouterr().err


def test_unusable_truth_or_recording_is_a_clear_error(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording, config_path, _, _ = session
    old_truth = tmp_path / "old.jsonl"
    old_truth.write_text(
        '{"kind": "header", "format": "wmps-sim-truth/1", "clocks": {"1": {"tick_hz": 1e8}}}\n'
    )
    assert (
        main(
            [
                "report",
                str(recording),
                "--config",
                str(config_path),
                "--truth",
                str(old_truth),
                "-o",
                str(tmp_path / "r"),
            ]
        )
        == 1
    )
    assert "incomplete truth" in capsys.readouterr().err
    assert (
        main(
            [
                "report",
                str(tmp_path / "missing.wmpsrec"),
                "--config",
                str(config_path),
                "-o",
                str(tmp_path / "r"),
            ]
        )
        == 1
    )
    assert "cannot read recording" in capsys.readouterr().err


def test_a_recording_without_frames_gives_an_empty_report_not_a_crash(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path
) -> None:
    _, config_path, truth_path, _ = session
    empty = tmp_path / "empty.wmpsrec"
    RecordingSink(str(empty), {}).close()
    out = tmp_path / "r"
    assert _report(empty, config_path, out, "--truth", str(truth_path)) == 0
    table = _table(out)
    assert table
    assert {row["n"] for row in table.values()} == {"0"}
    assert (out / "visibility-target.png").stat().st_size > 0


# ---------------------------------------------------------------- pure parts, by hand


def test_angle_deviations_wrap_into_half_open_interval() -> None:
    np.testing.assert_allclose(
        wrap_deg(np.array([190.0, -180.0, 180.0, -190.0, 359.5])),
        [-170.0, 180.0, 180.0, 170.0, -0.5],
    )


def _row(cycle: int, x: float, kappa: float) -> PoseRow:
    return PoseRow(cycle, 0.1 * cycle, (x, 0.0, 0.0), (0.0, 0.0, kappa), 12)


def test_methods_are_paired_by_cycle_and_summarized() -> None:
    runs = ObjectRuns(
        "obj",
        ("1:1",),
        1,
        {
            "conventional": [_row(0, 1.0, 179.0), _row(1, 1.0, 10.0), _row(3, 3.0, 0.0)],
            "six_point": [_row(0, 1.5, -179.0), _row(2, 9.0, 0.0), _row(3, 2.5, 0.5)],
        },
    )
    d = against_method(runs, "six_point", "conventional")
    np.testing.assert_allclose(d.values[:, 0], [0.5, -0.5])  # cycle 2 has no reference
    np.testing.assert_allclose(d.values[:, 5], [2.0, 0.5])  # -179 - 179 wraps to +2
    # cycle 0: the reference stays put to cycle 1; cycle 3: it moved 2 mm from cycle 1
    assert d.still.tolist() == [True, False]
    rows = {(r.subset, r.axis): r for r in summarize([d])}
    x = rows[("all", "x_mm")]
    assert (x.n, x.mean, x.rms, x.max_abs) == (2, 0.0, 0.5, 0.5)
    assert x.std == pytest.approx(np.sqrt(0.5))
    still = rows[("still", "x_mm")]
    assert (still.n, still.mean, still.max_abs) == (1, 0.5, 0.5)
    assert np.isnan(still.std)


def test_three_point_starts_from_the_newest_earlier_pose() -> None:
    def pose(t_s: float) -> PoseSolution:
        return PoseSolution(
            method="m",
            R_obj2glob=np.eye(3),
            T_obj2glob_mm=np.zeros(3),
            covariance=np.eye(6),
            std_position_mm=np.zeros(3),
            std_rotation_deg=np.zeros(3),
            residuals_mm=np.zeros(6),
            rms_residual_mm=0.0,
            n_planes=6,
            receivers_used=(0, 1, 2),
            plane_rows=np.arange(6),
            t_s=t_s,
        )

    priors = ThreePointPriors()
    assert priors.prior("obj", 1.0, 1.0) is None
    conventional, own, later = pose(0.9), pose(0.95), pose(1.9)
    priors.seed["obj"] = (4, conventional)
    assert priors.prior("obj", 1.0, 1.0) is conventional  # the paper's start
    priors.own["obj"] = (4, own)
    assert priors.prior("obj", 1.0, 1.0) is own  # same cycle: its own result
    priors.seed["obj"] = (7, later)
    assert priors.prior("obj", 2.0, 1.0) is later  # a newer pose of another method
    assert priors.prior("obj", 3.5, 1.0) is None  # older than the engine keeps priors


def test_clock_inversion_follows_a_restart() -> None:
    # boot: seconds = 1.00001 t + 100; restart at t = 50: seconds = 1.00001 (t - 50)
    clock = ProcessorClock(1e-5, ((0.0, 0.0, 100.0), (50.0, 50.0, 0.0)))
    readings = np.array([100.0 + 1.00001 * 10.0, 1.00001 * 5.0])
    np.testing.assert_allclose(clock.true_times(readings), [10.0, 55.0])


# ------------------------------------------------- what the table tells, where it goes


def _report(recording: Path, config: Path, out: Path, *extra: str) -> int:
    return main(["report", str(recording), "--config", str(config), "-o", str(out), *extra])


def test_table_says_how_many_cycles_each_method_determined(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path
) -> None:
    """Each method's rows are over its own poses: behind the board the conventional method
    gives none, so without the counts it would look as good as the methods that never
    failed, and without a truth file its own count (it is the reference) was nowhere."""
    recording, config_path, truth_path, emulator = session
    runs = solve_recording(load_config(config_path), recording).objects["target"]
    cycles = len(runs.cycles)
    clock = emulator.truth.clock(1)
    clear = [c for c in runs.cycles if clock.true_time(c.t_s) < BOARD_FROM_S - 0.1]
    conventional = len(runs.poses["conventional"])
    assert len(clear) <= conventional < cycles  # the board stops it, as in the paper
    for extra in (("--truth", str(truth_path)), ()):
        out = tmp_path / ("truth" if extra else "plain")
        assert _report(recording, config_path, out, *extra) == 0
        for (method, _), row in _table(out).items():
            assert (int(row["poses"]), int(row["cycles"])) == (len(runs.poses[method]), cycles)
        line = f"{cycles} cycles; poses determined: " + ", ".join(
            f"{m} {len(runs.poses[m])}" for m in METHODS
        )
        assert line in (out / "deviations.md").read_text()


def test_a_damaged_recording_is_reported_around_the_damage_and_said(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A zeroed block in the middle: the report covers the cycles on both sides (it said
    nothing of what the reader skipped, and exited 0), and its last line says what."""
    recording, config_path, _, _ = session
    data = recording.read_bytes()
    middle = len(data) // 2
    damaged = tmp_path / "damaged.wmpsrec"
    damaged.write_bytes(data[:middle] + bytes(2000) + data[middle + 2000 :])
    whole = solve_recording(load_config(config_path), recording).objects["target"].cycles
    assert _report(damaged, config_path, tmp_path / "out") == 1
    assert "1 damaged stretch(es)" in capsys.readouterr().err.splitlines()[-1]
    kept = solve_recording(load_config(config_path), damaged).objects["target"].cycles
    assert kept[-1].t_s == whole[-1].t_s  # the cycles after the damage are there
    assert len(whole) - 4 <= len(kept) < len(whole)


def test_an_object_the_truth_file_lacks_is_named_not_silently_empty(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path
) -> None:
    recording, config_path, truth_path, _ = session
    renamed = tmp_path / "renamed.toml"
    renamed.write_text(config_path.read_text().replace('name = "target"', 'name = "tool"'))
    out = tmp_path / "r"
    assert _report(recording, renamed, out, "--truth", str(truth_path)) == 0
    assert {row["n"] for row in _table(out).values()} == {"0"}
    assert (
        "No deviation: the truth file has no object 'tool'." in (out / "deviations.md").read_text()
    )


def test_an_outdir_that_cannot_be_used_fails_before_the_work(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording, config_path, _, _ = session
    a_file = tmp_path / "taken"
    a_file.write_text("")
    assert _report(recording, config_path, a_file) == 1
    err = capsys.readouterr().err
    assert f"cannot create {a_file}" in err
    assert "solved" not in err  # refused before the recording was solved


def test_a_figure_that_cannot_be_written_is_one_line_not_a_traceback(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording, config_path, _, _ = session
    out = tmp_path / "r"
    blocked = out / "deviations-target-six_point.png"
    blocked.mkdir(parents=True)  # what a full disk or a read-only file does to savefig
    assert _report(recording, config_path, out) == 1
    err = capsys.readouterr().err
    assert f"wmps-acq report: cannot write {blocked}" in err
    assert "Traceback" not in err


def test_truth_of_a_moving_object_is_interpolated_to_a_micrometre(tmp_path: Path) -> None:
    """Between the truth file's 50 Hz samples a moving object's reference must stay exact
    to well below the deviations measured (~0.05 mm): a straight line between samples
    of the seed scenario's minimum-jerk move errs by ~0.03 mm."""
    emulator = Emulator(Scenario.load(SCENARIOS / "liu2013.toml"))
    path = tmp_path / "truth.jsonl"
    write_truth_jsonl(emulator.truth, path, 3.0)
    truth = load_truth(path)
    t_true = np.linspace(2.0, 3.0, 997)  # the first move starts after the 2 s dwell
    clock = emulator.truth.clock(1)
    readings = np.array([clock.seconds(t) for t in t_true])
    R, T, true_speed = truth.at("target", 1, readings)
    R_exact, T_exact = emulator.truth.pose_at(
        "target", np.array([clock.true_time(r) for r in readings])
    )
    assert np.abs(T - T_exact).max() < 1e-3
    angle = Rotation.from_matrix(R).inv() * Rotation.from_matrix(R_exact)
    assert np.degrees(angle.magnitude()).max() < 1e-3
    dt = 1e-4
    _, ahead = emulator.truth.pose_at("target", t_true + dt)
    _, behind = emulator.truth.pose_at("target", t_true - dt)
    speed = np.linalg.norm(ahead - behind, axis=1) / (2 * dt)
    np.testing.assert_allclose(true_speed, speed, atol=0.05)


def test_a_report_interrupted_fails_and_says_so(
    session: tuple[Path, Path, Path, Emulator], tmp_path: Path,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Ctrl-C while solving: the report is not written, so not exit 0 (it was 0, silently)."""
    def interrupted(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    recording, config_path, _, _ = session
    monkeypatch.setattr("wmps_acq.report.solve_recording", interrupted)
    assert _report(recording, config_path, tmp_path / "out") == 1
    assert "wmps-acq report: interrupted" in capsys.readouterr().err
