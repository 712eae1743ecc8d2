"""The service beside the in-repo SITL in PX4 mode, where PX4 differs from ArduPilot:

- nothing that would move the vehicle is streamed while it is disarmed or on the ground: no
  setpoint until it is armed and airborne, then only a hold at its own pose (never the search
  altitude) until OFFBOARD is selected;
- stopping the service (SIGTERM) while it searches hands the vehicle over to AUTO.LOITER (Hold),
  so PX4's offboard-loss failsafe does not fire: the vehicle stays armed in Hold at the search
  altitude instead of flying home.
"""
import math
import time

from harness import (
    AUTOPILOT, GIMBAL, MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE, MAV_CMD_NAV_TAKEOFF,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_RESULT_ACCEPTED, NOTICE_ENGAGED, UP, armed,
    px4_main_mode, wait_until,
)

SPEEDUP = 2.0  # PX4's >= 2 Hz pre-OFFBOARD setpoint rule runs in simulation time
PX4_AUTO = 4
PX4_SUB_LOITER = 3
PX4_SUB_TAKEOFF = 2
PX4_SUB_LAND = 6
PX4_POSCTL = 3
MAV_LANDED_STATE_ON_GROUND = 1


def px4_sub_mode(custom_mode: int) -> int:
    return (custom_mode >> 24) & 0xFF


def _altitude_at(gcs, t):
    before = [m for at, m in gcs.select("LOCAL_POSITION_NED", AUTOPILOT) if at <= t]
    return -before[-1].z if before else 0.0


def test_px4_nothing_is_streamed_to_a_landed_vehicle(sitl_rig):
    # 10 Hz setpoints: PX4 wants >= 2 Hz of simulation time before OFFBOARD.
    rig = sitl_rig(autopilot="px4", speedup=SPEEDUP,
                   service={"mission": {"setpoint_rate_hz": 10.0}})
    gcs = rig.gcs
    t0 = time.monotonic()
    time.sleep(2.0)  # disarmed on the ground, the service running
    assert not rig.setpoints(since=t0), "setpoints to a disarmed vehicle on the ground"
    assert gcs.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_AUTO,
                       PX4_SUB_LOITER) == MAV_RESULT_ACCEPTED
    wait_until(lambda: gcs.command(MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED, 15,
               "PX4 accepting ARM", poll=0.5)
    t_armed = time.monotonic()
    time.sleep(1.0)
    assert not rig.setpoints(since=t_armed), "setpoints to an armed vehicle on the ground"
    # PX4's own take-off (MIS_TAKEOFF_ALT): in the air the service streams a hold at the
    # vehicle's pose, so that OFFBOARD may be selected, and nothing that climbs.
    assert gcs.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                       float("nan")) == MAV_RESULT_ACCEPTED
    wait_until(lambda: rig.setpoints(since=t_armed), 20, "a hold setpoint in the air")
    time.sleep(2.0)
    # The first hold comes once PX4 itself says the vehicle has left the ground (the landed
    # state it sent the service, as the relay saw it).
    t_first = rig.setpoints(since=t_armed)[0][0]
    states = rig.ap_relay.select(UP, kind="EXTENDED_SYS_STATE", until=t_first)
    assert states and states[-1][1].landed_state != MAV_LANDED_STATE_ON_GROUND, \
        "a setpoint while PX4 said ON_GROUND"
    for t, sp in rig.setpoints(since=t_armed):
        altitude = _altitude_at(gcs, t)
        assert -sp.z <= altitude + 0.5, f"a climb ({-sp.z:.1f} m) streamed at {altitude:.1f} m"
    # After OFFBOARD the service climbs to the search altitude and engages.
    assert gcs.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) \
        == MAV_RESULT_ACCEPTED
    rig.service_gcs.wait_notice(NOTICE_ENGAGED, 20, since=t_armed)


def test_px4_stop_hands_the_vehicle_over_to_hold(sitl_rig):
    rig = sitl_rig(autopilot="px4", speedup=SPEEDUP, auto_start=True)
    rig.wait_engaged_airborne(altitude_m=9.0, timeout=40)
    time.sleep(1.0)
    t_stop = time.monotonic()
    assert rig.service.stop(timeout=6) == 0, rig.describe()

    def in_hold(m):
        return (px4_main_mode(m.custom_mode), px4_sub_mode(m.custom_mode)) == (
            PX4_AUTO, PX4_SUB_LOITER)

    t_hold, _ = rig.gcs.wait_autopilot("AUTO.LOITER after the stop", 5, since=t_stop,
                                       where=in_hold)
    # Well past PX4's offboard-loss timeout (1 s): still armed in Hold, at the search altitude.
    time.sleep(3.0)
    _, hb = rig.gcs.wait_autopilot("a later HEARTBEAT", 3, since=time.monotonic(),
                                   where=lambda m: True)
    assert in_hold(hb) and armed(hb), f"custom_mode {hb.custom_mode:#x}, armed {armed(hb)}"
    altitude = _altitude_at(rig.gcs, time.monotonic())
    assert 8.5 < altitude < 11.5, f"{altitude:.1f} m after the stop (RTL climbs to 30 m)"
    print(f"PX4 in Hold {t_hold - t_stop:.2f} s after SIGTERM, at {altitude:.1f} m")


def _pitch_deg(q):
    w, x, y, z = q
    ax_down = 2 * (x * z - w * y)  # the optical axis' down component, from q * x
    return -math.degrees(math.asin(max(-1.0, min(1.0, ax_down))))


def test_px4_gimbal_is_taken_back_after_land_and_re_engage(sitl_rig):
    """PX4 takes gimbal control on LAND (pointing it ahead) and releases it to nobody; when the
    operator switches back to OFFBOARD in the air the service engages again, takes control
    (GIMBAL_MANAGER_STATUS names it) and points the camera down again."""
    rig = sitl_rig(autopilot="px4", speedup=SPEEDUP, auto_start=True,
                   service={"mission": {"setpoint_rate_hz": 10.0}})
    # PX4 takes the gimbal the moment LAND starts. A gimbal command the service sent before
    # the GIMBAL_MANAGER_STATUS saying so reached it arrives after the switch and is refused
    # (the search planner moves the gimbal every frame, so one is often in flight).
    rig.tolerated["not_in_control"] = 3
    gcs = rig.gcs
    rig.wait_engaged_airborne(altitude_m=9.0, timeout=40)

    def primary(who):
        return lambda m: (m.primary_control_sysid, m.primary_control_compid) == who

    gcs.wait("the service in control of the gimbal", 5, kind="GIMBAL_MANAGER_STATUS",
             src=AUTOPILOT, where=primary((1, 191)))
    t_land = time.monotonic()
    assert gcs.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_AUTO,
                       PX4_SUB_LAND) == MAV_RESULT_ACCEPTED
    gcs.wait("PX4 releasing the gimbal to nobody", 5, kind="GIMBAL_MANAGER_STATUS",
             src=AUTOPILOT, since=t_land, where=primary((0, 0)))
    gcs.wait("the gimbal pointed ahead", 5, kind="GIMBAL_DEVICE_ATTITUDE_STATUS", src=GIMBAL,
             since=t_land, where=lambda m: abs(_pitch_deg(m.q)) < 5.0)
    assert _altitude_at(gcs, time.monotonic()) > 3.0, "landed already: too slow a test"
    t_back = time.monotonic()
    assert gcs.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0) \
        == MAV_RESULT_ACCEPTED, "OFFBOARD again (the service streams a hold in the air)"
    rig.service_gcs.wait_notice(NOTICE_ENGAGED, 10, since=t_back)
    gcs.wait("the service in control of the gimbal again", 5, kind="GIMBAL_MANAGER_STATUS",
             src=AUTOPILOT, since=t_back, where=primary((1, 191)))
    gcs.wait("the camera pointed down again", 8, kind="GIMBAL_DEVICE_ATTITUDE_STATUS",
             src=GIMBAL, since=t_back, where=lambda m: _pitch_deg(m.q) < -30.0)
