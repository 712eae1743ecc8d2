"""The search itself, with the real binaries: a fixed-seed Monte Carlo world (the demo's, from
config/experiments/demo.toml) written out by `radiovis-sim world`, flown by `radiovis` beside
`radiovis-sim sitl` after an operator's GUIDED, arm and take-off, observed by pymavlink.

`radiovis-sim world` also writes what the Monte Carlo predicts for that world: the detection
frame over 100 independent estimator draws (the world - target path, noise, detection draws -
fixed). The end-to-end detection must fall within that range, and the service's
RADIOVIS_ESTIMATE, frame by frame against the SITL's ground truth, must then track the target.
"""
import csv
import json
import math
import subprocess
import tomllib

from harness import SERVICE, wait_until

from conftest import REPO

SPEEDUP = 20.0  # 100 frames of 3 s: 15 s of wall-clock time
# Median error over the last 50 frames. With the search planner and the pixel likelihood
# (demo.toml extends search.toml) the Monte Carlo's 100 replicas of this world give
# 0.4 / 0.6 / 0.7 m (min / median / max, sim/tests/e2e.rs prints them). The bound leaves room
# for pairing an estimate with the truth of a neighbouring frame (the target moves 1.4 m per
# frame); with the binary likelihood, which localises only to the footprint, it was 30 m.
TRACKING_BOUND_M = 3.0


def write_world(bin_dir, out_dir):
    """Run `radiovis-sim world` for the demo's world; returns (sitl, service, prediction)."""
    subprocess.run(
        [bin_dir / "radiovis-sim", "world", "--config",
         REPO / "config" / "experiments" / "demo.toml", "--replicas", "100", "--out", out_dir],
        check=True, timeout=120, capture_output=True)
    with open(out_dir / "sitl.toml", "rb") as f:
        sitl = tomllib.load(f)
    with open(out_dir / "service.toml", "rb") as f:
        service = tomllib.load(f)
    prediction = json.loads((out_dir / "prediction.json").read_text())
    # The rig wires the links (relays, OS-chosen ports) and passes seed and speed-up.
    for cfg in (sitl, service):
        cfg.pop("links", None)
    return sitl, service, prediction


def read_truth(rig, frames):
    """The SITL's ground truth (truth.csv, a row per camera frame, `frames` of them) and the
    frames the camera saw the target in (at least one)."""
    with open(rig.dir / "truth.csv") as f:
        truth = list(csv.DictReader(f))
    assert len(truth) == frames
    detected = [int(r["frame_seq"]) for r in truth if r["detected"] == "1"]
    assert detected, "the target was never detected"
    return truth, detected


def map_errors(estimates, truth):
    """The MAP estimate's error (m) against the truth, frame by frame, and the median and the
    maximum of the last 50 frames' errors."""
    errors = [math.hypot(e.map_n_m - float(r["target_n"]), e.map_e_m - float(r["target_e"]))
              for e, r in zip(estimates, truth)]
    tail = sorted(errors[-50:])
    return errors, 0.5 * (tail[24] + tail[25]), tail[-1]


def test_fixed_seed_world_is_detected_within_the_predicted_frames_and_tracked(
        sitl_rig, bin_dir, tmp_path):
    sitl, service, prediction = write_world(bin_dir, tmp_path / "world")
    predicted = [t for t in prediction["t_d"] if t is not None]
    assert prediction["detected"] >= 99, f"not a world the Monte Carlo solves: {prediction}"
    frames = sitl["max_frames"]
    assert not service["autopilot"]["auto_start"], "the operator starts the mission"

    rig = sitl_rig(speedup=SPEEDUP, seed=sitl["seed"], sitl=sitl, service=service)
    rig.fly_guided(service["mission"]["altitude_m"])
    # The SITL stops by itself after `max_frames` camera frames.
    sim_s = frames * sitl["detector"]["frame_period_s"]
    wait_until(lambda: not rig.sim.alive(), sim_s / SPEEDUP + 20, "the SITL's last frame")
    assert rig.sim.popen.returncode == 0, rig.describe()

    truth, detected = read_truth(rig, frames)
    t_d = detected[0]
    print(f"end to end: first detection at frame {t_d}, {len(detected)} detections; "
          f"the Monte Carlo: median {prediction['t_d_p50']}, p90 {prediction['t_d_p90']}, "
          f"range {min(predicted)}..{max(predicted)} over {prediction['replicas']} replicas")
    assert t_d <= max(predicted), (t_d, prediction)

    # One RADIOVIS_ESTIMATE per camera frame, in frame order; the last one may still be in
    # flight when the SITL exits.
    wait_until(lambda: len(rig.estimates()) >= frames, 5, "the last frame's estimate")
    estimates = [m for _, m in rig.estimates()]
    assert len(estimates) == frames, (len(estimates), frames)
    assert all(m.get_srcComponent() == SERVICE[1] for m in estimates)
    assert all(e.detected for e in estimates[t_d:]), "the detection flag latches"
    assert all(e.first_detection_seq == t_d for e in estimates[t_d:])
    errors, median, worst = map_errors(estimates, truth)
    print(f"MAP error over the last 50 frames: median {median:.1f} m, max {worst:.1f} m")
    assert median < TRACKING_BOUND_M, errors
