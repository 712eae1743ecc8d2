"""Optional: the search beside a real ArduPilot Copter SITL binary.

Runs only when RADIOVIS_ARDUPILOT_SITL names an `arducopter` SITL binary built from
ArduPilot's source (how: docs/deployment.md; nothing of ArduPilot is in this repository), and
is skipped with a message otherwise, so CI passes without it. The defaults file
`Tools/autotest/default_params/copter.parm` is found next to the binary's source tree
(`<tree>/build/sitl/bin/arducopter`), or named by RADIOVIS_ARDUPILOT_DEFAULTS.

The layout is the documented one (docs/deployment.md) on OS-chosen ports: SERIAL0 a pymavlink
GCS, SERIAL1 radiovis, SERIAL2 `radiovis-sim sitl --autopilot external` (gimbal device,
radio, camera and target). The world is the demo's (`radiovis-sim world`), flown with the
tuned speed parameters it needs (WPNAV_SPEED 2000, WPNAV_ACCEL 1000, ANGLE_MAX 4500,
PSC_JERK_XY 30). Two flows: the operator's (GUIDED, arm - retried while ArduPilot refuses
with "Need Position Estimate" - and take-off to 10 m with the service already running), and
`--auto-start` started together with ArduPilot. Both must reach a detection.
"""
import csv
import math
import os
import time
from pathlib import Path

import pytest

from harness import (
    AUTOPILOT, ARDUPILOT_GUIDED, LOOPBACK, MAV_RESULT_ACCEPTED, MAV_STATE_STANDBY,
    NOTICE_ENGAGED, SERVICE, Gcs, MavPeer, Proc, free_udp_ports, merge, real_autopilot_file,
    toml_text, wait_until,
)
from test_search import write_world

ENV = "RADIOVIS_ARDUPILOT_SITL"
SPEEDUP = 5  # ArduPilot's EKF waits ~8 s for GPS at 5x instead of ~40 s
PARAMS = {
    "MNT1_TYPE": 6, "MNT1_DEFLT_MODE": 2, "SERIAL1_PROTOCOL": 2, "SERIAL2_PROTOCOL": 2,
    "WPNAV_SPEED": 2000, "WPNAV_ACCEL": 1000, "ANGLE_MAX": 4500, "PSC_JERK_XY": 30,
}


def copter_parm(exe: Path) -> Path:
    named = os.environ.get("RADIOVIS_ARDUPILOT_DEFAULTS")
    parm = Path(named) if named else \
        exe.resolve().parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm"
    if not parm.is_file():
        pytest.fail(f"{parm} not found: set RADIOVIS_ARDUPILOT_DEFAULTS")
    return parm


class RealArduPilot:
    """arducopter + radiovis-sim (external) + radiovis, wired as documented."""

    def __init__(self, rv, bin_dir, work: Path, sitl: dict, service: dict, auto_start: bool):
        exe = real_autopilot_file(ENV, "ArduPilot SITL")
        work.mkdir(parents=True, exist_ok=True)
        self.work = work
        self.gcs_port, self.companion_port, self.gimbal_port, self.sensors_port = \
            free_udp_ports(4)
        gimbal_parm = work / "radiovis.parm"
        gimbal_parm.write_text("".join(f"{k} {v}\n" for k, v in PARAMS.items()))
        self.gcs = Gcs(rv, 0, spec=f"udpin:{LOOPBACK}:{self.gcs_port}")
        self.service_gcs = MavPeer(rv, f"udpin:{LOOPBACK}:0", "service gcs")
        sitl_cfg = merge(sitl, {"links": {
            "autopilot_link": f"udpin:{LOOPBACK}:{self.gimbal_port}",
            "sensors_link": f"udpout:{LOOPBACK}:{self.sensors_port}",
            "gcs_link": "",
        }})
        (work / "sitl.toml").write_text(toml_text(sitl_cfg))
        service_cfg = merge(service, {
            "links": {"autopilot": f"udpin:{LOOPBACK}:{self.companion_port}",
                      "sensors": f"udpin:{LOOPBACK}:{self.sensors_port}"},
            "autopilot": {"kind": "ardupilot"},
        })
        (work / "service.toml").write_text(toml_text(service_cfg))
        self.procs = []
        argv = [bin_dir / "radiovis", "--config", work / "service.toml",
                "--gcs", f"udpout:{LOOPBACK}:{self.service_gcs.port}",
                "--tlog", work / "service.tlog"]
        if auto_start:
            argv.append("--auto-start")
        self.procs.append(Proc("radiovis", argv, work))
        self.procs.append(Proc("arducopter", [
            exe, "-w", "--model", "+", "--speedup", SPEEDUP,
            "--defaults", f"{copter_parm(exe)},{gimbal_parm}",
            "--home", "-35.363261,149.165230,584,353",
            "--serial0", f"udpclient:{LOOPBACK}:{self.gcs_port}",
            "--serial1", f"udpclient:{LOOPBACK}:{self.companion_port}",
            "--serial2", f"udpclient:{LOOPBACK}:{self.gimbal_port}"], work))
        self.sim = Proc("radiovis-sim", [
            bin_dir / "radiovis-sim", "sitl", "--config", work / "sitl.toml",
            "--autopilot", "external", "--speedup", SPEEDUP, "--seed", sitl["seed"],
            "--truth", work / "truth.csv"], work)
        self.procs.append(self.sim)

    def describe(self, tail: int = 30) -> str:
        return "\n".join(f"--- {p.name} (exit {p.popen.poll()}) ---\n"
                         + "\n".join(p.output().splitlines()[-tail:]) for p in self.procs)

    def close(self):
        for p in self.procs:
            try:
                p.stop(timeout=5)
            finally:
                p.kill()
        self.gcs.close()
        self.service_gcs.close()


def fly(rv, bin_dir, tmp_path, auto_start: bool):
    sitl, service, prediction = write_world(bin_dir, tmp_path / "world")
    rig = RealArduPilot(rv, bin_dir, tmp_path / "rig", sitl, service, auto_start)
    try:
        rig.gcs.wait("ArduPilot HEARTBEAT", 60, kind="HEARTBEAT", src=AUTOPILOT)
        t0 = time.monotonic()
        if not auto_start:
            # As an operator: wait for the end of the boot (MAV_STATE_STANDBY; ArduPilot sets
            # STABILIZE from its mode switch then, overwriting an earlier GUIDED).
            rig.gcs.wait_autopilot("ArduPilot booted", 60,
                                   where=lambda m: m.system_status == MAV_STATE_STANDBY)
            # Streams start at 0 on every link: ask for the position on the GCS port too.
            rig.gcs.send(rig.gcs.mav.command_long_encode(1, 1, 511, 0, 32, 100_000, 0, 0, 0,
                                                         0, 0))
            assert rig.gcs.set_mode(ARDUPILOT_GUIDED, timeout=10) == MAV_RESULT_ACCEPTED
            wait_until(lambda: rig.gcs.arm(timeout=5) == MAV_RESULT_ACCEPTED, 180,
                       "ArduPilot accepting ARM", poll=1.0)
            assert rig.gcs.takeoff(service["mission"]["altitude_m"]) == MAV_RESULT_ACCEPTED
        rig.service_gcs.wait_notice(NOTICE_ENGAGED, 240, since=t0)
        frames = sitl["max_frames"]
        sim_s = frames * sitl["detector"]["frame_period_s"]
        wait_until(lambda: not rig.sim.alive(), sim_s / SPEEDUP + 120, "the SITL's last frame")
        with open(rig.work / "truth.csv") as f:
            truth = list(csv.DictReader(f))
        detected = [int(r["frame_seq"]) for r in truth if r["detected"] == "1"]
        estimates = [m for _, m in rig.service_gcs.select("RADIOVIS_ESTIMATE", SERVICE)]
        print(f"real ArduPilot ({'auto start' if auto_start else 'operator flow'}): "
              f"{len(truth)} frames, first detection at "
              f"{detected[0] if detected else None}; Monte Carlo median "
              f"{prediction['t_d_p50']}; {len(estimates)} estimates")
        assert detected, "no detection beside the real ArduPilot\n" + rig.describe()
        if estimates:
            last = estimates[-1]
            t = truth[-1]
            err = math.hypot(last.map_n_m - float(t["target_n"]),
                             last.map_e_m - float(t["target_e"]))
            print(f"final MAP error {err:.1f} m")
    finally:
        rig.close()
        print(rig.describe())


def test_operator_flow_beside_a_real_ardupilot(rv, bin_dir, tmp_path):
    fly(rv, bin_dir, tmp_path, auto_start=False)


def test_auto_start_together_with_a_real_ardupilot(rv, bin_dir, tmp_path):
    fly(rv, bin_dir, tmp_path, auto_start=True)
