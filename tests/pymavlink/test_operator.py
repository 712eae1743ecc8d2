"""The operator's flows against the in-repo SITL in ArduPilot mode, which behaves as a real
ArduPilot Copter does where the service depends on it: a position setpoint that arrives while
the copter is still on the ground replaces the NAV_TAKEOFF target (it stays landed and
disarms), arming is refused until the EKF is ready, and ArduPilot switches to STABILIZE as it
finishes booting.

- The old service behaviour (setpoints streamed from the moment of arming) now leaves the
  SITL on the ground, as it left the real ArduPilot.
- The documented operator flow (GUIDED, arm, NAV_TAKEOFF with the service already running)
  climbs, the service engages at the search altitude only (nothing streamed while on the
  ground), and the target of the demo's world is detected.
- `--auto-start`, started before the SITL has finished booting, waits for readiness, takes
  off and detects the target in the same world.
"""
import math
import time

from harness import (
    AUTOPILOT, MAV_FRAME_LOCAL_NED, MAV_RESULT_ACCEPTED, MAV_STATE_STANDBY, ARDUPILOT_GUIDED,
    NOTICE_ENGAGED,
    SERVICE, Gcs, SitlOnly, armed, wait_until,
)
from test_search import write_world

SPEEDUP = 20.0
NOTICE_ON_GROUND = "radiovis: armed on the ground, awaiting take-off"
NOTICE_CLIMBING = "radiovis: climbing to the search altitude"
POSITION_ONLY = 3576
MAV_LANDED_STATE_ON_GROUND = 1


def test_setpoints_streamed_on_the_ground_leave_the_sitl_landed(bin_dir, tmp_path, rv):
    """What the old service did to a real ArduPilot: GUIDED, arm, NAV_TAKEOFF, and at once
    position setpoints at 10 m at 4 Hz. The take-off is replaced before lift-off: the copter
    stays on the ground and disarms (DISARM_DELAY)."""
    sitl = SitlOnly(bin_dir, tmp_path / "sitl", speedup=4.0,
                    sitl={"vehicle": {"arm_delay_s": 0.0}})
    sitl.start()
    gcs = Gcs(rv, sitl.gcs_port)
    try:
        # As an operator: after the boot (ArduPilot then sets STABILIZE from its mode switch).
        gcs.wait("autopilot HEARTBEAT after the boot", 10, kind="HEARTBEAT", src=AUTOPILOT,
                 where=lambda m: m.system_status == MAV_STATE_STANDBY)
        assert gcs.set_mode(ARDUPILOT_GUIDED) == MAV_RESULT_ACCEPTED
        wait_until(lambda: gcs.arm() == MAV_RESULT_ACCEPTED, 20, "arming accepted", poll=0.25)
        t_arm = time.monotonic()
        assert gcs.takeoff(10.0) == MAV_RESULT_ACCEPTED

        def setpoint():
            gcs.send(gcs.mav.set_position_target_local_ned_encode(
                0, AUTOPILOT[0], AUTOPILOT[1], MAV_FRAME_LOCAL_NED, POSITION_ONLY,
                0.0, 0.0, -10.0, 0, 0, 0, 0, 0, 0, 0, 0))

        # Stream for 15 s of simulation time (4 Hz of simulation time).
        t_end = time.monotonic() + 15.0 / 4.0
        while time.monotonic() < t_end:
            setpoint()
            time.sleep(0.25 / 4.0)
        highest = min(m.z for _, m in gcs.select("LOCAL_POSITION_NED", AUTOPILOT, since=t_arm))
        assert highest > -0.5, f"the copter lifted off to {-highest:.2f} m"
        last_hb = gcs.select("HEARTBEAT", AUTOPILOT)[-1][1]
        assert not armed(last_hb), "still armed on the ground after DISARM_DELAY"
    finally:
        gcs.close()
        sitl.close()
        print(sitl.describe())


def _altitude_at(gcs, t):
    """The vehicle's altitude (m, up) in the last LOCAL_POSITION_NED before time `t`."""
    before = [m for at, m in gcs.select("LOCAL_POSITION_NED", AUTOPILOT) if at <= t]
    return -before[-1].z if before else 0.0


def _landed_state_at(gcs, t):
    """EXTENDED_SYS_STATE.landed_state last reported before time `t` (None before any)."""
    before = [m for at, m in gcs.select("EXTENDED_SYS_STATE", AUTOPILOT) if at <= t]
    return before[-1].landed_state if before else None


def _landed_state_after(gcs, t):
    """EXTENDED_SYS_STATE.landed_state first reported after time `t` (None if none was)."""
    after = [m for at, m in gcs.select("EXTENDED_SYS_STATE", AUTOPILOT) if at > t]
    return after[0].landed_state if after else None


def _check_flight(rig, frames, prediction, t0):
    """Detected within the Monte Carlo's replicas, every setpoint streamed in the air, the
    search engaged at the search altitude."""
    import csv

    sim_s = frames * rig.sitl_config["detector"]["frame_period_s"]
    wait_until(lambda: not rig.sim.alive(), sim_s / SPEEDUP + 60, "the SITL's last frame")
    assert rig.sim.popen.returncode == 0, rig.describe()
    with open(rig.dir / "truth.csv") as f:
        truth = list(csv.DictReader(f))
    detected = [int(r["frame_seq"]) for r in truth if r["detected"] == "1"]
    predicted = [t for t in prediction["t_d"] if t is not None]
    assert detected, "the target was never detected"
    assert detected[0] <= max(predicted), (detected[0], prediction)

    setpoints = rig.setpoints(since=t0)
    assert setpoints, "no setpoints"
    # On the ground: the autopilot's landed states on both sides of the setpoint said so and
    # the vehicle had not left the ground. The GCS sees EXTENDED_SYS_STATE less often than the
    # service does, so the last ON_GROUND before a setpoint alone is not proof: at lift-off
    # the service may already have had the autopilot's TAKEOFF (a CI run saw one setpoint at
    # 0.1 m that way); a setpoint streamed to a landed vehicle is followed by ON_GROUND.
    on_ground = [round(_altitude_at(rig.gcs, t), 2) for t, _ in setpoints
                 if _landed_state_at(rig.gcs, t) == MAV_LANDED_STATE_ON_GROUND
                 and _landed_state_after(rig.gcs, t) in (MAV_LANDED_STATE_ON_GROUND, None)
                 and _altitude_at(rig.gcs, t) < 0.2]
    assert not on_ground, \
        f"setpoints streamed to a vehicle on the ground (altitudes {on_ground[:5]})"
    t_engaged, _ = rig.service_gcs.wait_notice(NOTICE_ENGAGED, 1, since=t0)
    # The service engages at >= 9 m (its 1 m tolerance) by its own, faster position stream;
    # the GCS's view may be a tenth of a second older.
    assert _altitude_at(rig.gcs, t_engaged) >= 8.5, "engaged below the search altitude"
    return detected[0]


def test_operator_flow_climbs_engages_at_altitude_and_detects(sitl_rig, bin_dir, tmp_path):
    sitl, service, prediction = write_world(bin_dir, tmp_path / "world")
    rig = sitl_rig(speedup=SPEEDUP, seed=sitl["seed"], sitl=sitl, service=service)
    t0 = rig.fly_guided(service["mission"]["altitude_m"], timeout=30)
    texts = [m.text for _, m in rig.service_gcs.select("STATUSTEXT", SERVICE, since=t0)]
    assert NOTICE_ON_GROUND in texts, texts
    assert texts.index(NOTICE_ON_GROUND) < texts.index(NOTICE_ENGAGED), texts
    t_d = _check_flight(rig, sitl["max_frames"], prediction, t0)
    print(f"operator flow: detected at frame {t_d}")
    _check_marker(rig)


def _check_marker(rig):
    """The MAP estimate as an ADSB_VEHICLE map marker on the service's GCS link: callsign
    RVTARGET, at the estimate's position (flat earth around the SITL's home, within 1 m of the
    last RADIOVIS_ESTIMATE before it)."""
    home = rig.sitl_config.get("home", {})
    lat0, lon0 = home.get("lat_deg", 45.4064), home.get("lon_deg", 11.8768)
    markers = rig.service_gcs.select("ADSB_VEHICLE", SERVICE)
    assert len(markers) >= 5, f"{len(markers)} markers"
    estimates = rig.service_gcs.select("RADIOVIS_ESTIMATE", SERVICE)
    r = 6_378_137.0
    for t, m in markers[-5:]:
        assert m.callsign.rstrip("\x00") == "RVTARGET", m
        n = math.radians(m.lat * 1e-7 - lat0) * r
        e = math.radians(m.lon * 1e-7 - lon0) * r * math.cos(math.radians(lat0))
        est = [x for at, x in estimates if at <= t][-1]
        err = math.hypot(n - est.map_n_m, e - est.map_e_m)
        assert err < 1.0, (err, m, est)


def test_auto_start_before_the_autopilot_finished_booting(sitl_rig, bin_dir, tmp_path):
    sitl, service, prediction = write_world(bin_dir, tmp_path / "world")
    # ArduPilot's own EKF wait (40 s of simulation time), not the rigs' shortened one.
    sitl.setdefault("vehicle", {})["arm_delay_s"] = 40.0
    t0 = time.monotonic()
    # The rig starts the service first, then the SITL (which boots: STABILIZE, then arming
    # refused until its EKF is ready).
    rig = sitl_rig(speedup=SPEEDUP, seed=sitl["seed"], sitl=sitl, service=service,
                   auto_start=True)
    rig.service_gcs.wait_notice(NOTICE_ENGAGED, 60, since=t0)
    t_d = _check_flight(rig, sitl["max_frames"], prediction, t0)
    print(f"auto start: detected at frame {t_d}")
