"""Time to calibrate 4 transmitters from 200 scale-bar positions (goal: < 10 s, one core).

Two measurements, both on one core (BLAS threads pinned to 1 before numpy loads):

1. the estimation alone (`wmps_acq.calibration.calibrate`: bearings, relative
   orientation, chaining, bundle adjustment, covariance, report) on an exact
   generated session (tests/test_calibration_generator.py, 2 arcsec noise);
2. the whole command, ``wmps-acq calibrate`` on an emulated recording of the
   same size (simulator/, 2 arcsec noise): reading and decoding the frames,
   still-window segmentation, estimation, writing the file. The emulation
   itself is not timed.

Both print the accuracy next to the time: the normalised extrinsic errors
(estimate - truth) / sigma and the RMS difference of points measured in the
volume with the estimated and the true extrinsics.

    .venv/bin/python bench/calibrate.py            # 200 positions
    .venv/bin/python bench/calibrate.py --positions 50
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the tests' helpers, as `tests.<module>`

from tests.test_calibration_command import calibrate_cli, file_errors, write_config  # noqa: E402
from tests.test_calibration_generator import (  # noqa: E402
    bar_scenario,
    make_scene,
    record,
    seed_intrinsics,
    volume_rms_mm,
)
from wmps_acq.calibration import calibrate  # noqa: E402

N_TX = 4


def normalised(R_est: np.ndarray, T_est: np.ndarray, std: np.ndarray, R: np.ndarray,
               T: np.ndarray) -> np.ndarray:
    """(estimate - truth) / sigma of the free transmitters (rows of std that are non-zero)."""
    z = []
    for k in range(len(R)):
        if std[k, 0] > 0:
            w = Rotation.from_matrix(R_est[k] @ R[k].T).as_rotvec()
            z.append(np.concatenate([w, T_est[k] - T[k]]) / std[k])
    return np.concatenate(z)


def bench_estimation(positions: int) -> None:
    scene = make_scene(n_tx=N_TX, n_positions=positions, seed=11)
    start = time.process_time()
    cal = calibrate(scene.problem)
    cpu = time.process_time() - start
    R_g, T_g = scene.truth_in_gauge()
    std = np.sqrt(np.stack([np.diag(c) for c in cal.result.covariance]))
    z = normalised(cal.result.R, cal.result.T, std, R_g, T_g)
    rms = volume_rms_mm(scene.problem.intrinsics, scene.R_true, scene.T_true, R_g, T_g,
                        cal.result.R, cal.result.T)
    print(f"estimation  {N_TX} tx x {positions} positions, {len(scene.problem.crossings)} "
          f"crossings: {cpu:.2f} s CPU; |z| max {np.max(np.abs(z)):.2f}, mean z^2 "
          f"{np.mean(z**2):.2f}; volume RMS {rms * 1000:.1f} um")


def bench_command(positions: int) -> None:
    scenario, R, T = bar_scenario(N_TX, positions, seed=12)
    with tempfile.TemporaryDirectory() as tmp:
        recording, out = Path(tmp, "bar.wmpsrec"), Path(tmp, "calibration.toml")
        start = time.perf_counter()
        record(scenario, recording)
        emulation = time.perf_counter() - start
        config = write_config(Path(tmp, "wmps.toml"), N_TX)
        start = time.process_time()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            status = calibrate_cli(recording, config, out)
        cpu = time.process_time() - start
        if status != 0:
            raise SystemExit(f"calibrate failed with status {status}")
        z, R_est, T_est = file_errors(out, R[0].T @ R, (T - T[0]) @ R[0])
        size = recording.stat().st_size
    rms = volume_rms_mm(seed_intrinsics(N_TX), R, T, R[0].T @ R, (T - T[0]) @ R[0], R_est, T_est)
    print(f"command     {N_TX} tx x {positions} positions ({scenario.duration_s:.0f} s session, "
          f"{size / 1e6:.1f} MB recording, emulated in {emulation:.1f} s): {cpu:.2f} s CPU; "
          f"|z| max {np.max(np.abs(z)):.2f}, mean z^2 {np.mean(z**2):.2f}; "
          f"volume RMS {rms * 1000:.1f} um")


def main_bench() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--positions", type=int, default=200)
    args = parser.parse_args()
    bench_estimation(args.positions)
    bench_command(args.positions)
    print("goal: < 10 s on one core")


if __name__ == "__main__":
    main_bench()
