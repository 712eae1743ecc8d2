"""Optional: the search beside a real PX4 SITL (SIH quadrotor, no Gazebo).

Runs only when RADIOVIS_PX4_SITL names a script that starts PX4 SIH in a fresh working copy
(for example the `run-px4.sh` of docs/deployment.md: `PX4_SIM_MODEL=sihsim_quadx
PX4_SIMULATOR=sihsim PX4_PARAM_MNT_MODE_IN=4 PX4_PARAM_MNT_MODE_OUT=2 bin/px4 -d etc`), and is
skipped with a message otherwise, so CI passes without it. Nothing of PX4 is in this
repository.

PX4's MAVLink instances have fixed ports: the GCS instance sends to 14550, the offboard
instance to 14540 (radiovis), the onboard camera instance to 14030 (`radiovis-sim sitl
--autopilot external`: PX4's `-m gimbal` instance ignores requests for the vehicle's pose, so
the sim must sit on an onboard one). Flow: auto start (AUTO.LOITER, arm, take-off, OFFBOARD,
climb), the search to a detection, LOITER and back to OFFBOARD, LAND and OFFBOARD again in the
air with the gimbal taken back, and a clean stop that leaves PX4 in Hold.
"""
import os
import signal
import subprocess
import time

from harness import (
    AUTOPILOT, GIMBAL, LOOPBACK, MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_RESULT_ACCEPTED, NOTICE_ENGAGED, SERVICE, Gcs, MavPeer, Proc, armed, merge,
    real_autopilot_file, toml_text, wait_until,
)
from test_px4 import PX4_AUTO, PX4_SUB_LAND, PX4_SUB_LOITER, _pitch_deg, px4_sub_mode
from harness import px4_main_mode

ENV = "RADIOVIS_PX4_SITL"
GCS_PORT, OFFBOARD_PORT, ONBOARD_PORT, SENSORS_PORT = 14550, 14540, 14030, 14560


def mode(gcs, main, sub=0):
    return gcs.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


def test_search_land_and_stop_beside_a_real_px4(rv, bin_dir, tmp_path):
    script = real_autopilot_file(ENV, "PX4 SITL")
    work = tmp_path / "rig"
    work.mkdir()
    service = merge({"service": {"log_level": "info"}}, {
        "links": {"autopilot": f"udpin:{LOOPBACK}:{OFFBOARD_PORT}",
                  "sensors": f"udpin:{LOOPBACK}:{SENSORS_PORT}"},
        "autopilot": {"kind": "px4"},
        "mission": {"setpoint_rate_hz": 10.0},
    })
    (work / "service.toml").write_text(toml_text(service))
    sitl = {"autopilot": "external",
            "links": {"autopilot_link": f"udpin:{LOOPBACK}:{ONBOARD_PORT}",
                      "sensors_link": f"udpout:{LOOPBACK}:{SENSORS_PORT}", "gcs_link": ""}}
    (work / "sitl.toml").write_text(toml_text(sitl))
    gcs = Gcs(rv, 0, spec=f"udpin:{LOOPBACK}:{GCS_PORT}")
    service_gcs = MavPeer(rv, f"udpin:{LOOPBACK}:0", "service gcs")
    px4 = subprocess.Popen([str(script)], stdout=open(work / "px4.log", "wb"),
                           stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                           start_new_session=True)
    radiovis = Proc("radiovis", [bin_dir / "radiovis", "--config", work / "service.toml",
                                 "--auto-start", "--gcs",
                                 f"udpout:{LOOPBACK}:{service_gcs.port}"], work)
    sim = Proc("radiovis-sim", [bin_dir / "radiovis-sim", "sitl", "--config",
                                work / "sitl.toml", "--truth", work / "truth.csv"], work)
    try:
        t0 = time.monotonic()
        service_gcs.wait_notice(NOTICE_ENGAGED, 90, since=t0)
        t_engaged = time.monotonic()
        wait_until(lambda: any(m.detected for _, m in service_gcs.select(
            "RADIOVIS_ESTIMATE", SERVICE)), 90, "a detection beside the real PX4")
        first = next(m for _, m in service_gcs.select("RADIOVIS_ESTIMATE", SERVICE)
                     if m.detected)
        print(f"real PX4: engaged {t_engaged - t0:.1f} s after start, first detection at "
              f"frame {first.first_detection_seq}")

        # LOITER stops the service; OFFBOARD again resumes it.
        t = time.monotonic()
        assert mode(gcs, PX4_AUTO, PX4_SUB_LOITER) == MAV_RESULT_ACCEPTED
        service_gcs.wait_notice("radiovis: standby", 5, since=t)
        t = time.monotonic()
        assert mode(gcs, 6, 0) == MAV_RESULT_ACCEPTED
        service_gcs.wait_notice(NOTICE_ENGAGED, 10, since=t)

        # LAND: PX4 takes the gimbal and lets go; OFFBOARD again in the air: taken back.
        time.sleep(2.0)
        t_land = time.monotonic()
        assert mode(gcs, PX4_AUTO, PX4_SUB_LAND) == MAV_RESULT_ACCEPTED
        service_gcs.wait_notice("radiovis: standby", 5, since=t_land)
        time.sleep(2.0)
        t_back = time.monotonic()
        assert mode(gcs, 6, 0) == MAV_RESULT_ACCEPTED, "OFFBOARD again in the air"
        service_gcs.wait_notice(NOTICE_ENGAGED, 15, since=t_back)
        gcs.wait("the service in control of the gimbal again", 10,
                 kind="GIMBAL_MANAGER_STATUS", src=AUTOPILOT, since=t_back,
                 where=lambda m: (m.primary_control_sysid, m.primary_control_compid)
                 == (1, 191))
        gcs.wait("the camera pointed down again", 10, kind="GIMBAL_DEVICE_ATTITUDE_STATUS",
                 src=GIMBAL, since=t_back, where=lambda m: _pitch_deg(m.q) < -20.0)

        # A clean stop: PX4 in Hold, still armed, no offboard-loss failsafe.
        t_stop = time.monotonic()
        assert radiovis.stop(timeout=8) == 0
        time.sleep(3.0)
        _, hb = gcs.wait_autopilot("a HEARTBEAT after the stop", 3, since=time.monotonic(),
                                   where=lambda m: True)
        in_hold = (px4_main_mode(hb.custom_mode), px4_sub_mode(hb.custom_mode)) == (
            PX4_AUTO, PX4_SUB_LOITER)
        assert in_hold and armed(hb), f"after the stop: {hb.custom_mode:#x}, {armed(hb)}"
        print(f"real PX4: in Hold after the stop ({time.monotonic() - t_stop:.1f} s later)")
    finally:
        for p in (radiovis, sim):
            try:
                p.stop(timeout=5)
            finally:
                p.kill()
        os.killpg(px4.pid, signal.SIGTERM)
        try:
            px4.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(px4.pid, signal.SIGKILL)
        gcs.close()
        service_gcs.close()
        for name in ("radiovis.stderr", "radiovis-sim.stderr"):
            lines = (work / name).read_text().splitlines()[-15:]
            print(f"--- {name} ---\n" + "\n".join(lines))
