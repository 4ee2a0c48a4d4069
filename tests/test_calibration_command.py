"""`wmps-acq calibrate` end to end on emulated scale-bar sessions (issue 7 acceptance).

The emulator (simulator/) records sessions of 2, 3 and 4 transmitters with 2 arcsec
noise; the command turns each recording into a calibration file, which must agree
with the emulator's truth (re-expressed in the reference transmitter's frame) within
its stated uncertainty, measure the volume within 0.05 mm of the truth, and load
into a service configuration. Degenerate sessions exit 1 saying what is missing.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.recording import RecordingReader, RecordingWriter
from simulator.scenario import Scenario
from tests.test_calibration_generator import (
    CENTRE,
    DELTA_D,
    HALF,
    N1,
    N2,
    bar_scenario,
    observe,
    record,
    seed_intrinsics,
    volume_rms_mm,
)
from wmps_acq.cli import main
from wmps_acq.config import load_config, read_calibration, write_calibration
from wmps_acq.geometry import TransmitterArray, nearest_rotation
from wmps_acq.protocol import InputStats, Sweep, frame_datagram
from wmps_acq.protocol.decode import decode_frame

BAR = "1:1,1:2"
#: Static control receivers of the 3-transmitter session (global mm).
CONTROL = np.array([[-1200.0, -1100.0, 100.0], [1300.0, -900.0, 300.0], [1100.0, 1200.0, 1900.0],
                    [-1000.0, 1250.0, 1500.0], [0.0, 0.0, 1000.0], [200.0, -1300.0, 1800.0]])


def write_config(
    path: Path, n_tx: int, extra: str = "", delta_d_mm: list[float] = DELTA_D
) -> Path:
    """A service configuration with intrinsics only (what `calibrate` needs)."""
    blocks = [extra, '[[inputs]]\nkind = "udp"\nbind = "127.0.0.1:5005"\n']
    for k in range(n_tx):
        blocks.append(f"[[transmitters]]\nid = {k + 1}\nn1 = {N1[k]}\nn2 = {N2[k]}\n"
                      f"delta_d_mm = {delta_d_mm[k]}\n")
    path.write_text("\n".join(blocks), encoding="utf-8")
    return path


def calibrate_cli(
    recording: Path, config: Path, out: Path, *extra: str, length: int = 1200
) -> int:
    """``wmps-acq calibrate`` on the bar receivers 1:1, 1:2; the exit status."""
    return main(["calibrate", str(recording), "--config", str(config), "--bar", BAR,
                 "--bar-length-mm", str(length), "-o", str(out), *extra])


def file_errors(
    path: Path, R_gauge: np.ndarray, T_gauge: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised errors (estimate - truth) / sigma of the free transmitters of a
    calibration file (a fixed reference has zero sigma), and its R, T."""
    calibration = read_calibration(path)
    transmitters = calibration.transmitters
    # the joint covariance of all of them is written too, in their order (its blocks'
    # agreement with the 1-sigmas is checked on reading)
    assert calibration.extrinsic_covariance is not None
    assert calibration.extrinsic_covariance.transmitters == tuple(t.id for t in transmitters)
    R_est = np.array([t.rotation for t in transmitters])
    T_est = np.array([t.translation_mm for t in transmitters])
    z = []
    for k, t in enumerate(transmitters):
        assert t.rotation_std_deg is not None
        assert t.translation_std_mm is not None
        if max(t.translation_std_mm) == 0.0:
            continue
        w = Rotation.from_matrix(R_est[k] @ R_gauge[k].T).as_rotvec()
        z.append(np.degrees(w) / np.array(t.rotation_std_deg))
        z.append((T_est[k] - T_gauge[k]) / np.array(t.translation_std_mm))
    return np.concatenate(z), R_est, T_est


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, np.ndarray,
                                                                           np.ndarray]]:
    """Recordings (and true R, T) of the emulated sessions, made once for the module."""
    out = {}
    for name, n_tx, n_pos, rotate in [("2tx", 2, 50, True), ("3tx", 3, 50, True),
                                      ("4tx", 4, 50, True), ("fixed", 2, 15, False)]:
        # The 4-transmitter session has reflections: 1% of the crossings 0.2-3 degrees off.
        scenario, R, T = bar_scenario(n_tx, n_pos, seed=n_tx, rotate_bar=rotate,
                                      control_xyz_mm=CONTROL if n_tx == 3 else None,
                                      outlier_probability=0.01 if n_tx == 4 else 0.0)
        path = tmp_path_factory.mktemp(name) / "bar.wmpsrec"
        record(scenario, path)
        out[name] = (path, R, T)
    return out


@pytest.mark.parametrize("name", ["2tx", "3tx", "4tx"])
def test_emulated_sessions_calibrate_within_stated_uncertainty(
    name: str, sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    recording, R_true, T_true = sessions[name]
    n_tx = len(R_true)
    config = write_config(tmp_path / "wmps.toml", n_tx)
    out = tmp_path / "calibration.toml"
    status = calibrate_cli(recording, config, out)
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert "bar length error" in captured.out
    cal = read_calibration(out)
    assert cal.calibration.reference_transmitter == 1
    assert cal.calibration.bar_positions >= 45
    # Truth in the gauge frame: the reference transmitter's.
    R0, T0 = R_true[0], T_true[0]
    R_gauge, T_gauge = R0.T @ R_true, (T_true - T0) @ R0
    z, R_est, T_est = file_errors(out, R_gauge, T_gauge)
    assert z.size == 6 * (n_tx - 1)
    assert np.max(np.abs(z)) < 4.5
    assert np.mean(z**2) < 3.0  # one session: 6 to 18 parameters, a loose chi-square bound
    rms = volume_rms_mm(seed_intrinsics(n_tx), R_true, T_true, R_gauge, T_gauge, R_est, T_est)
    assert rms < 0.05


def test_a_session_under_period_jitter_finds_every_dwell_and_calibrates_honestly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """5 ppm revolution-to-revolution jitter puts ~13 arcsec (1-sigma) on a difference of
    two crossings near theta = 2 pi: the fixed 15 arcsec motion threshold cut the dwells
    (11-36 of 50 positions found in four sessions, dozens of good samples removed as
    spikes). Measured from the sweeps' periods first, the jitter raises the thresholds."""
    scenario, R_true, T_true = bar_scenario(2, 50, seed=1, rate_jitter=5e-6)
    recording = tmp_path / "bar.wmpsrec"
    record(scenario, recording)
    out = tmp_path / "calibration.toml"
    assert calibrate_cli(recording, write_config(tmp_path / "wmps.toml", 2), out) == 0
    assert "ppm period jitter in the sweeps' periods" in capsys.readouterr().err
    assert read_calibration(out).calibration.bar_positions >= 48
    R0, T0 = R_true[0], T_true[0]
    R_gauge, T_gauge = R0.T @ R_true, (T_true - T0) @ R0
    z, R_est, T_est = file_errors(out, R_gauge, T_gauge)
    assert np.max(np.abs(z)) < 4.5
    rms = volume_rms_mm(seed_intrinsics(2), R_true, T_true, R_gauge, T_gauge, R_est, T_est)
    assert rms < 0.05


def test_a_damaged_session_is_calibrated_from_what_is_around_the_damage_and_said(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A zeroed block in the middle of the recording: the positions on both sides are
    used (the reading used to stop at the damage), and the output says
    what was skipped."""
    recording, _, _ = sessions["2tx"]
    data = recording.read_bytes()
    middle = len(data) // 2
    damaged = tmp_path / "damaged.wmpsrec"
    damaged.write_bytes(data[:middle] + bytes(2000) + data[middle + 2000 :])
    out = tmp_path / "calibration.toml"
    assert calibrate_cli(damaged, write_config(tmp_path / "wmps.toml", 2), out) == 0
    assert "1 damaged stretch(es)" in capsys.readouterr().err
    assert read_calibration(out).calibration.bar_positions >= 45


def test_the_file_says_which_bar_it_assumed_and_a_stale_temporary_is_no_obstacle(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A calibration is traceable to its bar only if the file names the bar, its length
    and the uncertainties assumed; it named the recording alone. And the file is written
    under a temporary name of its own: a fixed ``OUT.tmp`` (here left behind as a
    directory; as well another run's file) made the write fail."""
    recording, _, _ = sessions["2tx"]
    out = tmp_path / "calibration.toml"
    (tmp_path / "calibration.toml.tmp").mkdir()
    extra = ("--bar-sigma-mm", "0.004", "--bar-length-std-mm", "0.002")
    status = calibrate_cli(recording, write_config(tmp_path / "wmps.toml", 2), out, *extra)
    assert status == 0, capsys.readouterr().err
    header = read_calibration(out).calibration
    assert header.bar_receivers == tuple(BAR.split(","))
    assert (header.bar_length_mm, header.bar_sigma_mm, header.bar_length_std_mm) == (
        1200.0, 0.004, 0.002
    )
    assert header.control_points is None
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "calibration.toml", "calibration.toml.tmp", "wmps.toml"
    ]  # nothing of its own left beside it


def test_the_header_counts_the_bar_positions_the_calibration_used(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Transmitters 2 and 3 hidden for the session's first third: those dwells are still
    windows, but one transmitter locates no bar end, so the adjustment cannot use them.
    The header said 50 positions (the still windows) where the report said fewer."""
    recording, _, _ = sessions["3tx"]
    records = list(RecordingReader(recording))
    t_third = records[0].host_time_s + (records[-1].host_time_s - records[0].host_time_s) / 3
    part = tmp_path / "part.wmpsrec"
    with RecordingWriter(part, {"scenario": "transmitters 2, 3 hidden at first"}) as writer:
        for rec in records:
            for frame in frame_datagram(rec.frame, InputStats()):
                message = decode_frame(frame)
                hidden = isinstance(message, Sweep) and message.transmitter_id != 1
                if not (hidden and rec.host_time_s < t_third):
                    writer.write(rec.host_time_s, rec.source, frame)
    out = tmp_path / "calibration.toml"
    assert calibrate_cli(part, write_config(tmp_path / "wmps.toml", 3), out) == 0
    used = re.search(r"bar length error over (\d+) positions", capsys.readouterr().out)
    assert used is not None
    assert int(used.group(1)) < 45  # a third of the 50 were of no use
    assert read_calibration(out).calibration.bar_positions == int(used.group(1))


def test_calibration_file_loads_into_a_service_configuration(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
) -> None:
    # The service configuration names the calibration file before it exists: calibrate
    # reads it anyway (intrinsics only) and the service then loads the result.
    recording, _, _ = sessions["3tx"]
    service = write_config(tmp_path / "service.toml", 3, extra='calibration = "calibration.toml"')
    out = tmp_path / "calibration.toml"
    assert calibrate_cli(recording, service, out, "--reference-transmitter", "2") == 0
    loaded = load_config(service)
    by_id = {t.id: t for t in loaded.transmitters}
    np.testing.assert_allclose(np.array(by_id[2].rotation), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.array(by_id[2].translation_mm), 0.0, atol=1e-9)
    assert calibrate_cli(recording, service, out) == 0  # re-calibration over the old file
    assert load_config(service).transmitters[0].translation_mm == (0.0, 0.0, 0.0)


def service_volume_rms_mm(config: Path, R_true: np.ndarray, T_true: np.ndarray) -> float:
    """RMS error (mm) of points over the working volume measured the way the service does
    (`TransmitterArray` of the loaded configuration: its intrinsics and calibrated
    extrinsics) from the emulator's true crossings, against the truth in the frame of
    transmitter 1 (the gauge)."""
    array = TransmitterArray(load_config(config).transmitter_models())
    axes = [np.linspace(-1, 1, 5), np.linspace(-1, 1, 5), np.linspace(-1, 1, 4)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) * HALF + CENTRE
    point, tx, plane, theta = observe(seed_intrinsics(len(R_true)), R_true, T_true, grid)
    n, d, _, _ = array.planes(tx, plane, theta)
    A = np.zeros((len(grid), 3, 3))
    b = np.zeros((len(grid), 3))
    np.add.at(A, point, np.einsum("ni,nj->nij", n, n))
    np.add.at(b, point, -d[:, None] * n)
    measured = np.linalg.solve(A, b[..., None])[..., 0]
    error = measured - (grid - T_true[0]) @ R_true[0]
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


def test_recalibration_keeps_the_intrinsics_refined_before(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
) -> None:
    # delta_d of transmitter 2 is configured 5 mm off; --refine-intrinsics corrects it in
    # the calibration file. A later plain re-calibration estimates with the corrected value
    # (the configuration loads it from the file) and must write it again: the service
    # paired the new extrinsics with the configured 5 mm error, 2 mm off over the volume.
    recording, R_true, T_true = sessions["3tx"]
    wrong = [DELTA_D[0], DELTA_D[1] + 5.0, DELTA_D[2]]
    service = write_config(tmp_path / "service.toml", 3, 'calibration = "calibration.toml"',
                           wrong)
    out = tmp_path / "calibration.toml"
    assert calibrate_cli(recording, service, out, "--refine-intrinsics") == 0
    refined = service_volume_rms_mm(service, R_true, T_true)
    assert calibrate_cli(recording, service, out) == 0
    delta_d = [t.delta_d_mm for t in read_calibration(out).transmitters]
    assert delta_d[1] is not None
    assert abs(delta_d[1] - DELTA_D[1]) < 1.0
    assert service_volume_rms_mm(service, R_true, T_true) < refined + 0.01


def test_bar_never_rotated_exits_1_saying_so(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    recording, _, _ = sessions["fixed"]
    config = write_config(tmp_path / "wmps.toml", 2)
    status = calibrate_cli(recording, config, tmp_path / "out.toml")
    assert status == 1
    assert "bar was never rotated" in capsys.readouterr().err
    assert not (tmp_path / "out.toml").exists()


def test_transmitter_that_never_saw_the_bar_exits_1_naming_it(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    recording, _, _ = sessions["2tx"]
    config = write_config(tmp_path / "wmps.toml", 3)  # transmitter 3 is not in the session
    status = calibrate_cli(recording, config, tmp_path / "out.toml")
    assert status == 1
    assert "transmitter 3 never saw the bar" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "message"), [
    (["--bar", "1:1"], "two receivers"),
    (["--bar", "1:1,1:1"], "must differ"),
    (["--bar", "1:x,1:2"], "processor:channel"),
    (["--bar", BAR, "--reference-transmitter", "9"], "not configured"),
    # inf passed a `> 0` check: the scale unconstrained, a wrong calibration written
    (["--bar", BAR, "--bar-sigma-mm", "inf"], "--bar-sigma-mm must be a finite number > 0"),
    (["--bar", BAR, "--min-still-s", "-1"], "--min-still-s must be a finite number > 0"),
    (["--bar", BAR, "--motion-threshold-arcsec", "nan"], "--motion-threshold-arcsec must be"),
])
def test_bad_arguments_exit_2(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    config = write_config(tmp_path / "wmps.toml", 2)
    argv = ["calibrate", str(tmp_path / "none.wmpsrec"), "--config", str(config),
            "--bar-length-mm", "1200", "-o", str(tmp_path / "out.toml"), *args]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("where", ["a directory", "in no directory"])
def test_an_output_that_cannot_be_written_is_refused_before_the_work(
    where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(tmp_path / "wmps.toml", 2)
    out = tmp_path if where == "a directory" else tmp_path / "missing" / "cal.toml"
    assert calibrate_cli(tmp_path / "none.wmpsrec", config, out) == 2
    err = capsys.readouterr().err
    assert str(out.name if where == "a directory" else out.parent) in err
    assert "Traceback" not in err


def test_control_points_that_are_no_text_are_a_bad_argument(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(tmp_path / "wmps.toml", 2)
    binary = tmp_path / "points.csv"
    binary.write_bytes(b"\xff\xfe\x00binary")
    status = calibrate_cli(tmp_path / "none.wmpsrec", config, tmp_path / "out.toml",
                           "--control-points", str(binary))  # fmt: skip
    assert status == 2
    assert "cannot read control points" in capsys.readouterr().err


def test_a_reference_transmitter_with_control_points_is_a_bad_argument(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Control points fix the frame, so a reference transmitter would be ignored: said, not
    silently dropped."""
    config = write_config(tmp_path / "wmps.toml", 2)
    points = tmp_path / "points.csv"
    points.write_text("1,5,0,0,0\n1,6,1000,0,0\n1,7,0,1000,0\n", encoding="utf-8")
    status = calibrate_cli(tmp_path / "none.wmpsrec", config, tmp_path / "out.toml",
                           "--control-points", str(points), "--reference-transmitter", "1")
    assert status == 2
    assert "exclude each other" in capsys.readouterr().err


def test_unreadable_recording_exits_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bogus = tmp_path / "bogus.wmpsrec"
    bogus.write_bytes(b"not a recording")
    config = write_config(tmp_path / "wmps.toml", 2)
    status = calibrate_cli(bogus, config, tmp_path / "out.toml")
    assert status == 1
    assert "not a wmps-acq recording" in capsys.readouterr().err


def test_control_points_give_the_global_frame_directly(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
) -> None:
    recording, R_true, T_true = sessions["3tx"]
    csv = tmp_path / "control.csv"
    lines = ["processor,channel,x_mm,y_mm,z_mm,sigma_mm"]
    lines += [f"1,{11 + i},{x},{y},{z},0.005" for i, (x, y, z) in enumerate(CONTROL)]
    csv.write_text("\n".join(lines) + "\n", encoding="utf-8")
    out = tmp_path / "calibration.toml"
    config = write_config(tmp_path / "wmps.toml", 3)
    assert calibrate_cli(recording, config, out, "--control-points", str(csv)) == 0
    header = read_calibration(out).calibration
    assert (header.reference_transmitter, header.control_points) == (None, "control.csv")
    z, R_est, T_est = file_errors(out, R_true, T_true)  # every transmitter is free here
    assert z.size == 3 * 6
    assert np.max(np.abs(z)) < 4.5
    assert volume_rms_mm(seed_intrinsics(3), R_true, T_true, R_true, T_true, R_est, T_est) < 0.05


def test_refined_intrinsics_are_written_and_read_back(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
) -> None:
    recording, _, _ = sessions["4tx"]
    out = tmp_path / "calibration.toml"
    config = write_config(tmp_path / "wmps.toml", 4)
    assert calibrate_cli(recording, config, out, "--refine-intrinsics") == 0
    for k, t in enumerate(read_calibration(out).transmitters):
        assert t.n1 is not None
        assert t.n2 is not None
        assert t.delta_d_mm is not None
        # The emulator uses the configured intrinsics: refinement must stay near them.
        n1 = np.array(N1[k]) / np.linalg.norm(N1[k])
        assert np.degrees(np.arccos(min(1.0, float(np.dot(t.n1, n1))))) < 0.01
        assert abs(t.delta_d_mm - DELTA_D[k]) < 1.0
        assert t.normal_std_deg is not None  # their 1-sigmas beside them
        assert t.delta_d_std_mm is not None
        assert 0.0 < abs(t.delta_d_mm - DELTA_D[k]) < 5 * t.delta_d_std_mm
    # with their joint covariance, the extrinsics' correlated with them, which a service
    # configuration naming the file takes (ten calibration parameters per transmitter)
    joint = read_calibration(out).extrinsic_covariance
    assert joint is not None
    assert joint.parameters == "extrinsics+intrinsics"
    assert np.array(joint.matrix).shape == (40, 40)
    service = write_config(tmp_path / "service.toml", 4, 'calibration = "calibration.toml"')
    array = load_config(service).transmitter_array()
    assert array.calibration_parameters == 10
    assert array.calibration_factor is not None
    covariance = array.calibration_factor @ array.calibration_factor.T
    order = [array.index_of(tid) for tid in joint.transmitters]
    rows = (10 * np.array(order)[:, None] + np.arange(10)).ravel()
    np.testing.assert_allclose(covariance[np.ix_(rows, rows)], np.array(joint.matrix),
                               rtol=1e-9, atol=1e-20)  # fmt: skip


def test_a_makers_intrinsics_uncertainty_is_held_and_considered(
    sessions: dict[str, tuple[Path, np.ndarray, np.ndarray]], tmp_path: Path,
) -> None:
    """calibrate holds the configured intrinsics and writes how its extrinsics absorbed
    an error of them (`[intrinsic_response]`); the service combines that with the
    intrinsics' 1-sigmas the configuration states now (a maker's certificate), so a
    certificate stated, changed or dropped after the calibration counts as it is."""
    recording, _, _ = sessions["3tx"]
    config = write_config(tmp_path / "wmps.toml", 3, 'calibration = "calibration.toml"')
    text = config.read_text(encoding="utf-8")
    out = tmp_path / "calibration.toml"
    assert calibrate_cli(recording, config, out) == 0
    calibration = read_calibration(out)
    response = calibration.intrinsic_response
    assert response is not None
    assert np.array(response.matrix).shape == (18, 12)
    assert not np.array(response.matrix)[:6].any()  # the reference's extrinsics are fixed
    assert calibration.extrinsic_covariance is not None
    assert calibration.extrinsic_covariance.parameters == "extrinsics"
    assert load_config(config).transmitter_array().calibration_parameters == 6  # none stated

    def stated(normal_std_deg: list[float]) -> TransmitterArray:
        line = f"normal_std_deg = {normal_std_deg}\ndelta_d_std_mm = 0.01\n"
        config.write_text(text.replace(f"delta_d_mm = {DELTA_D[1]}\n",
                                       f"delta_d_mm = {DELTA_D[1]}\n{line}"),
                          encoding="utf-8")  # fmt: skip
        loaded = load_config(config)
        assert loaded.warnings() == []
        return loaded.transmitter_array()

    for std in ([0.001, 0.001, 0.002], [0.003, 0.003, 0.006]):  # a certificate changed
        array = stated(std)
        assert array.calibration_parameters == 10
        assert array.calibration_factor is not None
        covariance = array.calibration_factor @ array.calibration_factor.T
        k = array.index_of(2)
        intrinsic = 10 * k + 6 + np.arange(4)
        np.testing.assert_allclose(np.sqrt(np.diag(covariance)[intrinsic]),
                                   [*np.radians(std), 0.01], rtol=1e-9)  # fmt: skip
        M = np.array(response.matrix)[6 * k : 6 * k + 6, 4 * k : 4 * k + 4]
        S = covariance[np.ix_(intrinsic, intrinsic)]
        np.testing.assert_allclose(covariance[np.ix_(10 * k + np.arange(6), intrinsic)],
                                   M @ S, rtol=1e-6, atol=1e-30)  # fmt: skip
        assert np.abs(M).max() > 0.0  # the extrinsics absorbed some of it
    # an earlier calibrate's file (no response) beside stated intrinsics: warned of
    write_calibration(out, calibration.calibration, calibration.transmitters,
                      calibration.extrinsic_covariance)  # fmt: skip
    config.write_text(text.replace(f"delta_d_mm = {DELTA_D[1]}\n",
                                   f"delta_d_mm = {DELTA_D[1]}\ndelta_d_std_mm = 0.01\n"),
                      encoding="utf-8")  # fmt: skip
    [warning] = load_config(config).warnings()
    assert "without [intrinsic_response]" in warning


@pytest.mark.slow
def test_shipped_scale_bar_scenario_calibrates_the_seed_paper_transmitters(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    # simulator/scenarios/scale-bar.toml: the seed paper's two transmitters (30 and 35
    # rev/s, 2 ppm period jitter), a 1000 mm bar at 30 poses held 1.5 s each.
    scenario = Scenario.load(Path(__file__).parents[1] / "simulator/scenarios/scale-bar.toml")
    recording = tmp_path / "scale-bar.wmpsrec"
    record(scenario, recording)
    config = write_config(tmp_path / "wmps.toml", 2)
    out = tmp_path / "calibration.toml"
    assert calibrate_cli(recording, config, out, length=1000) == 0
    assert "period jitter" in capsys.readouterr().err
    R_true = np.array([nearest_rotation(t.rotation) for t in scenario.transmitters])
    T_true = np.array([t.translation_mm for t in scenario.transmitters])
    R_gauge, T_gauge = R_true[0].T @ R_true, (T_true - T_true[0]) @ R_true[0]
    z, _, _ = file_errors(out, R_gauge, T_gauge)
    assert np.max(np.abs(z)) < 4.5
