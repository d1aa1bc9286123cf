""".venv/bin/python benchmarks/calibration.py [--profile ur5-cb3] [--cases 4] [--formats ur-rtde rtde ros2]

`skillbus calibrate` on generated recordings: how well it recovers hidden parameters.

For each case (a hidden servo lag shift, payload and friction compensation on the
profile), skillbus.calib.synthetic generates a 10 s recording of the simulated arm with a
real encoder's noise (0.1 mrad on actual_q, seeded), writes it in each input format
(ur-rtde CSV with the command, RTDE CSV without it, ROS 2 bag with JointTrajectory
commands and joint states), reads it back and calibrates it with the defaults of
`skillbus calibrate` (payload_mass, friction_compensation and, but for the bag, tracking_lag
fitted; the hidden arms keep the profile's tracking_lag). The table gives
each estimate's error and standard error; the issue's targets are the lag within
+-0.5 ms and the payload within +-0.3 kg (issue 22, "Calibration").

These are recordings of the model itself: they test the method and its code, not how
well the profile describes a real arm (docs/calibration.md, "skillbus calibrate").

Writes benchmarks/results/calibration.json and .md. About 10-25 s per case and format on one core.
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
#: (servo lag shift in ms, payload kg, friction compensation) hidden from the calibration.
CASES = ((1.2, 1.6, 0.9), (-2.0, 0.5, 0.9), (3.0, 2.5, 0.8), (0.0, 0.0, 0.95))
FORMATS = ("ur-rtde", "rtde", "ros2")
LAG_TARGET_MS, PAYLOAD_TARGET_KG = 0.5, 0.3


def run_case(profile: str, case: tuple[float, float, float], formats: list[str], seed: int, duration: float,
             noise: float, folder: Path) -> list[dict]:
    from skillbus.calib import calibrate, read_recording, simulate_recording, write_csv, write_ros2_bag
    from skillbus.robot.profiles import SimConfig, profile_defaults

    shift_ms, payload, compensation = case
    nominal = SimConfig(**profile_defaults(profile))
    hidden = dataclasses.replace(
        nominal, payload_mass=payload, friction_compensation=compensation,
        servo_lag_per_lookahead=nominal.servo_lag_per_lookahead + 1e-3 * shift_ms / nominal.servo_lookahead_time)
    recording = simulate_recording(hidden, duration=duration, seed=seed, noise=noise)
    rows = []
    for fmt in formats:
        path = folder / f"case{seed}_{fmt}"
        if fmt == "ur-rtde":
            write_csv(recording, path.with_suffix(".csv"))
        elif fmt == "rtde":
            write_csv(recording, path.with_suffix(".csv"), command_prefix=None)
        else:
            write_ros2_bag(recording, path)
        t0 = time.perf_counter()
        result = calibrate([read_recording(path.with_suffix(".csv") if fmt != "ros2" else path, fmt)], profile)
        seconds = time.perf_counter() - t0
        est = result.estimates
        row: dict = {"profile": profile, "format": fmt, "hidden_lag_ms": 1e3 * hidden.servo_lag,
                     "hidden_payload_kg": payload, "hidden_compensation": compensation, "seconds": seconds,
                     "evaluations": result.tracking.get("evaluations"),
                     "residual_rms_mrad": result.tracking["after"]["rms_mrad"]}
        if "servo_lag_per_lookahead" in est:
            e = est["servo_lag_per_lookahead"]
            row["lag_ms"] = 1e3 * result.config.servo_lag
            row["lag_error_ms"] = row["lag_ms"] - row["hidden_lag_ms"]
            row["lag_se_ms"] = 1e3 * e.se * result.config.servo_lookahead_time
        e = est["payload_mass"]
        row.update(payload_kg=e.value, payload_error_kg=e.value - payload, payload_se_kg=e.se)
        e = est["friction_compensation"]
        row.update(compensation=e.value, compensation_error=e.value - compensation, compensation_se=e.se)
        row["within_targets"] = (abs(row.get("lag_error_ms", 0.0)) <= LAG_TARGET_MS
                                 and abs(row["payload_error_kg"]) <= PAYLOAD_TARGET_KG)
        rows.append(row)
        print(line(row), flush=True)
    return rows


HEADER = ("| format | hidden lag (ms) | lag error (ms) | lag SE (ms) | hidden payload (kg) | payload error (kg) | "
          "payload SE (kg) | hidden comp. | comp. error | residual RMS (mrad) | evals | s | within targets |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")


def line(r: dict) -> str:
    lag = (f"{r['lag_error_ms']:+.3f} | {r['lag_se_ms']:.3f}" if "lag_error_ms" in r else "(no command) | ")
    return (f"| {r['format']} | {r['hidden_lag_ms']:.2f} | {lag} | {r['hidden_payload_kg']:.2f} | "
            f"{r['payload_error_kg']:+.4f} | {r['payload_se_kg']:.4f} | {r['hidden_compensation']:.2f} | "
            f"{r['compensation_error']:+.4f} | {r['residual_rms_mrad']:.3f} | {r['evaluations']} | "
            f"{r['seconds']:.1f} | {'yes' if r['within_targets'] else 'NO'} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[2])
    parser.add_argument("--profile", choices=("ur5-cb3", "ur5e"), default="ur5-cb3")
    parser.add_argument("--cases", type=int, default=len(CASES), help=f"how many of the {len(CASES)} cases to run")
    parser.add_argument("--formats", nargs="+", choices=FORMATS, default=list(FORMATS))
    parser.add_argument("--duration", type=float, default=10.0, help="s of each recording")
    parser.add_argument("--noise", type=float, default=1e-4, help="rad of encoder noise on actual_q")
    args = parser.parse_args(argv)
    if not 1 <= args.cases <= len(CASES):
        parser.error(f"--cases {args.cases}, expected 1-{len(CASES)}")
    print(HEADER)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed, case in enumerate(CASES[: args.cases]):
            rows += run_case(args.profile, case, args.formats, seed, args.duration, args.noise, Path(tmp))
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "calibration.json").write_text(json.dumps(rows, indent=1) + "\n")
    (RESULTS / "calibration.md").write_text(HEADER + "\n" + "\n".join(line(r) for r in rows) + "\n")
    worst_lag = max((abs(r["lag_error_ms"]) for r in rows if "lag_error_ms" in r), default=float("nan"))
    worst_payload = max(abs(r["payload_error_kg"]) for r in rows)
    print(f"worst lag error {worst_lag:.3f} ms (target {LAG_TARGET_MS}), worst payload error {worst_payload:.4f} kg "
          f"(target {PAYLOAD_TARGET_KG}); {sum(r['within_targets'] for r in rows)}/{len(rows)} within targets")
    return 0 if all(r["within_targets"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
