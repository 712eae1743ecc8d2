"""The real `radiovis` service beside the real `radiovis-sim sitl` vehicle, driven and observed
by pymavlink over loopback UDP (wiring in harness.py):

- every component's HEARTBEAT (autopilot, gimbal, radio, camera, service) with plausible fields;
- an operator's GUIDED, arm and NAV_TAKEOFF engage the service (auto start off);
- LOITER stops the service's setpoints within 1 s, GUIDED resumes them;
- the PX4-like vehicle accepts OFFBOARD from the service's auto start, arms and climbs;
- cutting the autopilot's stream to the service (a relay) gives the link-lost phase and stops
  commanding; restoring it re-engages;
- garbage, NaN, out-of-range and unknown-system frames on the sensors link are dropped and
  counted, and the estimates stay finite and inside the geofence.

Every wait has a deadline; the `sitl_rig` fixture (conftest.py) stops both processes on
teardown, pass or fail.
"""
import math
import random
import socket
import time

import pytest

from harness import (
    AUTOPILOT, CAMERA, DOWN, GIMBAL, LOOPBACK, RADIO, SERVICE, UP,
    ARDUPILOT_GUIDED, ARDUPILOT_LOITER, PX4_MAIN_OFFBOARD,
    MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_INVALID, MAV_AUTOPILOT_PX4,
    MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, MAV_CMD_DO_SET_MODE, MAV_FRAME_LOCAL_NED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_RESULT_ACCEPTED,
    MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_STANDBY,
    MAV_TYPE_CAMERA, MAV_TYPE_GENERIC, MAV_TYPE_GIMBAL, MAV_TYPE_ONBOARD_CONTROLLER,
    MAV_TYPE_QUADROTOR,
    NOTICE_AUTO_START, NOTICE_ENGAGED, NOTICE_LINK_LOST, NOTICE_REBOOT, NOTICE_SHUTDOWN,
    NOTICE_STANDBY,
    all_finite, armed, is_notice, px4_main_mode, status_lines, wait_until,
)

ALTITUDE_M = 10.0  # the service's mission.altitude_m (default)
MAV_STATE_BOOT = 1
GEOFENCE_M = 500.0  # the service's mission.geofence_*_m (default +-500 m)
POSITION_MASK = 3576  # SET_POSITION_TARGET_LOCAL_NED: position only (docs/mavlink.md §5)
COMMANDING = ("SET_POSITION_TARGET_LOCAL_NED", "GIMBAL_MANAGER_SET_ATTITUDE")
# PX4's ">= 2 Hz setpoints before OFFBOARD" rule runs in sim time: speedup at most 2.
PX4_AUTO_START = {"autopilot": "px4", "speedup": 2.0, "auto_start": True}


def check_estimates(estimates, particles=1000):
    """Every RADIOVIS_ESTIMATE is finite, inside the geofence and from the configured filter."""
    assert estimates, "no RADIOVIS_ESTIMATE"
    for _, e in estimates:
        values = [e.mean_n_m, e.mean_e_m, e.map_n_m, e.map_e_m, e.cov_nn, e.cov_ne, e.cov_ee,
                  e.n_eff, e.energy_used_m]
        assert all_finite(values), f"non-finite estimate {e}"
        for v in (e.mean_n_m, e.mean_e_m, e.map_n_m, e.map_e_m):
            assert abs(v) <= GEOFENCE_M, f"estimate outside the geofence: {e}"
        assert e.cov_nn >= 0 and e.cov_ee >= 0 and 0 < e.n_eff <= particles * 1.001, e
        assert e.particles == particles, e


def check_setpoint(sp):
    """A position-only local NED setpoint at the search altitude, addressed to the autopilot."""
    assert (sp.target_system, sp.target_component) == AUTOPILOT, sp
    assert sp.coordinate_frame == MAV_FRAME_LOCAL_NED and sp.type_mask == POSITION_MASK, sp
    assert abs(sp.z + ALTITUDE_M) < 1e-3, sp
    assert abs(sp.x) <= GEOFENCE_M and abs(sp.y) <= GEOFENCE_M, sp


def test_heartbeats_of_every_component(sitl_rig):
    """The autopilot, gimbal, radio and camera on the SITL's gcs link (the radio and camera
    also on its sensors link), and the service on its own gcs link (and towards the autopilot)
    all send HEARTBEAT."""
    rig = sitl_rig()
    _, ap = rig.gcs.wait("autopilot HEARTBEAT", 5, kind="HEARTBEAT", src=AUTOPILOT)
    assert (ap.type, ap.autopilot) == (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA), ap
    assert ap.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not armed(ap), ap
    assert ap.system_status in (MAV_STATE_BOOT, MAV_STATE_STANDBY), ap
    assert ap.mavlink_version == 3
    # As ArduPilot: BOOT first, then STABILIZE (its mode switch) in STANDBY.
    _, ap = rig.gcs.wait_autopilot("STABILIZE in STANDBY after the boot", 5,
                                   where=lambda m: m.system_status == MAV_STATE_STANDBY)
    assert ap.custom_mode == 0, ap

    _, gimbal = rig.gcs.wait("gimbal HEARTBEAT", 5, kind="HEARTBEAT", src=GIMBAL)
    assert (gimbal.type, gimbal.autopilot) == (MAV_TYPE_GIMBAL, MAV_AUTOPILOT_INVALID), gimbal

    # The radio and camera talk to the service on their own link (docs/deployment.md); a
    # ground station sees them too, as it would through a router.
    for src, mav_type in ((RADIO, MAV_TYPE_GENERIC), (CAMERA, MAV_TYPE_CAMERA)):
        _, hb = rig.sensors_relay.wait(UP, f"HEARTBEAT from {src}", 5, kind="HEARTBEAT", src=src)
        assert (hb.type, hb.autopilot) == (mav_type, MAV_AUTOPILOT_INVALID), hb
        assert hb.system_status == MAV_STATE_ACTIVE, hb
        _, hb = rig.gcs.wait(f"HEARTBEAT from {src} at the GCS", 5, kind="HEARTBEAT", src=src)
        assert (hb.type, hb.autopilot) == (mav_type, MAV_AUTOPILOT_INVALID), hb
    sensor_sources = {m.get_srcComponent() for _, m in rig.sensors_relay.select(UP, "HEARTBEAT")}
    assert sensor_sources == {RADIO[1], CAMERA[1]}, sensor_sources

    _, svc = rig.service_gcs.wait("service HEARTBEAT", 5, kind="HEARTBEAT", src=SERVICE)
    assert (svc.type, svc.autopilot) == (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID)
    assert svc.base_mode == 0 and svc.custom_mode == 0 and svc.mavlink_version == 3, svc
    rig.service_gcs.wait("service HEARTBEAT in standby", 5, kind="HEARTBEAT", src=SERVICE,
                         where=lambda m: m.system_status == MAV_STATE_STANDBY)
    # The same heartbeat goes to the autopilot and to the radio and camera.
    for relay in (rig.ap_relay, rig.sensors_relay):
        relay.wait(DOWN, f"service HEARTBEAT on the {relay.name}", 5, kind="HEARTBEAT",
                   src=SERVICE)
    # Nothing is commanded before an operator arms in GUIDED.
    assert not rig.setpoints(), "setpoints in standby"


def test_operator_guided_arm_takeoff_engages(sitl_rig):
    """auto_start off: the service waits in standby until an operator (the GCS on the SITL's
    gcs link) sets GUIDED, arms and takes off; then it engages, streams setpoints at the
    search altitude, the vehicle climbs and moves, and estimates arrive on the gcs link."""
    rig = sitl_rig()
    rig.service_gcs.wait_notice(NOTICE_STANDBY, 5)
    time.sleep(0.5)
    assert not rig.setpoints(), "setpoints before the operator engaged"

    t0 = rig.fly_guided(ALTITUDE_M)
    rig.gcs.wait_autopilot("armed GUIDED heartbeat", 5, since=t0,
                           where=lambda m: armed(m) and m.custom_mode == ARDUPILOT_GUIDED)
    t_engaged, _ = rig.service_gcs.wait_notice(NOTICE_ENGAGED, 1, since=t0)
    rig.service_gcs.wait("service HEARTBEAT ACTIVE", 3, kind="HEARTBEAT", src=SERVICE,
                         since=t_engaged, where=lambda m: m.system_status == MAV_STATE_ACTIVE)

    # Setpoints stream (>= 2 Hz) while engaged; the vehicle follows them horizontally.
    rig.wait_setpoint("setpoint while engaged", 2, since=t_engaged)
    t_check = time.monotonic()
    rig.gcs.wait("horizontal motion under the service's setpoints", 10,
                 kind="LOCAL_POSITION_NED", src=AUTOPILOT, since=t_engaged,
                 where=lambda m: math.hypot(m.x, m.y) > 0.5)
    window = rig.setpoints(since=t_check, until=time.monotonic())
    elapsed = time.monotonic() - t_check
    assert len(window) >= 2 * elapsed - 1, f"{len(window)} setpoints in {elapsed:.1f} s"
    for _, sp in rig.setpoints(since=t_engaged):
        check_setpoint(sp)

    # Estimates arrive on the service's gcs link, one per camera frame.
    wait_until(lambda: len(rig.estimates(since=t_engaged)) >= 5, 5, "5 estimates")
    check_estimates(rig.estimates())


def test_loiter_stops_setpoints_guided_resumes(sitl_rig):
    """A GCS switching to LOITER stops the service's setpoints (and gimbal commands) within
    1 s; switching back to GUIDED resumes them."""
    rig = sitl_rig()
    rig.fly_guided(ALTITUDE_M)
    rig.wait_setpoint("setpoint while engaged", 2, since=time.monotonic())

    t_switch = time.monotonic()
    assert rig.gcs.set_mode(ARDUPILOT_LOITER) == MAV_RESULT_ACCEPTED
    rig.gcs.wait_autopilot("LOITER heartbeat", 2, since=t_switch,
                           where=lambda m: m.custom_mode == ARDUPILOT_LOITER)
    t_standby, _ = rig.service_gcs.wait_notice(NOTICE_STANDBY, 1.0, since=t_switch)
    assert t_standby - t_switch < 1.0
    time.sleep(max(0.0, t_switch + 2.5 - time.monotonic()))
    late = [(t - t_switch, m.get_type()) for t, m in rig.ap_relay.select(DOWN, since=t_switch)
            if m.get_type() in COMMANDING and t - t_switch > 1.0]
    assert not late, f"commands more than 1 s after LOITER: {late[:5]}"

    t_back = time.monotonic()
    assert rig.gcs.set_mode(ARDUPILOT_GUIDED) == MAV_RESULT_ACCEPTED
    rig.service_gcs.wait_notice(NOTICE_ENGAGED, 2, since=t_back)
    t_first, _ = rig.wait_setpoint("setpoint after GUIDED", 2, since=t_back)
    assert t_first - t_back < 1.5
    rig.ap_relay.wait(DOWN, "gimbal attitude after GUIDED", 2,
                      kind="GIMBAL_MANAGER_SET_ATTITUDE", src=SERVICE, since=t_back)
    time.sleep(1.0)
    resumed = rig.setpoints(since=t_first)
    assert len(resumed) >= 3, f"{len(resumed)} setpoints in the second after resuming"
    for _, sp in resumed:
        check_setpoint(sp)


def test_px4_offboard_auto_start(sitl_rig):
    """The PX4-like vehicle (speedup 2: its >= 2 Hz pre-OFFBOARD setpoint rule runs in sim time)
    with the service's --auto-start: AUTO.LOITER, arm, NAV_TAKEOFF (MIS_TAKEOFF_ALT), then in
    the air the service primes a setpoint stream and switches to OFFBOARD; the vehicle reports
    OFFBOARD (main mode 6) armed, climbs to the search altitude and stays in OFFBOARD, and
    estimates arrive."""
    rig = sitl_rig(**PX4_AUTO_START)
    # The first heartbeat the SITL sent the service (the relay saw it from the start).
    _, boot = rig.ap_relay.wait(UP, "PX4 heartbeat", 5, kind="HEARTBEAT", src=AUTOPILOT)
    assert (boot.type, boot.autopilot) == (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4), boot
    assert px4_main_mode(boot.custom_mode) != PX4_MAIN_OFFBOARD and not armed(boot)

    def offboard(hb):
        return px4_main_mode(hb.custom_mode) == PX4_MAIN_OFFBOARD and armed(hb)

    t_offboard, hb = rig.gcs.wait_autopilot("OFFBOARD armed heartbeat", 20, where=offboard)
    assert hb.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, hb
    # AUTO.LOITER first, then OFFBOARD; the service streamed setpoints (in the air) before it
    # asked for OFFBOARD, and none while the vehicle was on the ground.
    modes = [(t, m) for t, m in rig.ap_relay.select(DOWN, kind="COMMAND_LONG", src=SERVICE)
             if m.command == MAV_CMD_DO_SET_MODE]
    assert [(m.param2, m.param3) for _, m in modes] == [(4, 3), (PX4_MAIN_OFFBOARD, 0)], modes
    t_set_offboard = modes[-1][0]
    primes = rig.setpoints(until=t_set_offboard)
    assert len(primes) >= 2, "setpoint stream before OFFBOARD"
    assert all(sp.z < -0.5 for _, sp in primes), "a setpoint to the vehicle on the ground"

    t_engaged, _ = rig.service_gcs.wait_notice(NOTICE_ENGAGED, 10)
    t_air, _ = rig.gcs.wait_altitude(ALTITUDE_M - 1.0, 20)
    # Still in OFFBOARD: the setpoint stream kept PX4's offboard-loss failsafe away.
    _, hb = rig.gcs.wait_autopilot("heartbeat after the climb", 3, since=t_air,
                                   where=lambda m: True)
    assert offboard(hb), f"left OFFBOARD: custom_mode {hb.custom_mode:#x}"
    for _, sp in rig.setpoints(since=t_engaged):
        check_setpoint(sp)
    wait_until(lambda: len(rig.estimates(since=t_offboard)) >= 5, 5, "5 estimates")
    check_estimates(rig.estimates())


def test_autopilot_link_loss_stops_commanding_and_recovers(sitl_rig):
    """Cutting the SITL's stream to the service (the relay stops forwarding it) makes the
    service announce "autopilot link lost" after link_timeout_s (2 s) and stop commanding;
    restoring it re-engages (no spurious reboot) and the setpoints flow again."""
    link_timeout_s = 2.0
    rig = sitl_rig(speedup=2.0, auto_start=True,
                   service={"autopilot": {"link_timeout_s": link_timeout_s}})
    rig.wait_engaged_airborne()
    rig.wait_setpoint("setpoint while engaged", 2, since=time.monotonic())

    t_cut = rig.ap_relay.cut(UP)
    t_lost, _ = rig.service_gcs.wait_notice(NOTICE_LINK_LOST, link_timeout_s + 2, since=t_cut)
    assert link_timeout_s - 0.3 <= t_lost - t_cut <= link_timeout_s + 1.0, t_lost - t_cut
    time.sleep(1.0)
    # The service's heartbeat (1 Hz) goes on while the link is lost: hold the cut until one
    # has passed the relay after the notice (a 1 s hold can fall between two of them).
    t_notice, _ = rig.ap_relay.wait(DOWN, "the link-lost notice towards the autopilot", 1.0,
                                    since=t_cut, where=is_notice(NOTICE_LINK_LOST))
    rig.ap_relay.wait(DOWN, "a service HEARTBEAT after the link-lost notice", 3.0,
                      kind="HEARTBEAT", src=SERVICE, since=t_notice)
    t_restore = rig.ap_relay.restore(UP)

    # What the service sent the autopilot after its link-lost notice, until the restore.
    down = rig.ap_relay.log(DOWN).snapshot()
    lost = next(i for i, (t, m) in enumerate(down)
                if t >= t_cut and is_notice(NOTICE_LINK_LOST)(m))
    during = [m.get_type() for t, m in down[lost + 1:] if t < t_restore]
    assert not [k for k in during if k in COMMANDING or k == "COMMAND_LONG"], during
    assert "HEARTBEAT" in during, "the service keeps its heartbeat while the link is lost"
    rig.service_gcs.wait("service HEARTBEAT CRITICAL while the link is lost", 0.1,
                         kind="HEARTBEAT", src=SERVICE, since=t_lost,
                         where=lambda m: m.system_status == MAV_STATE_CRITICAL)
    # Before the notice the service had not noticed yet: it still commanded after the cut.
    assert rig.setpoints(since=t_cut, until=down[lost][0])

    t_engaged, _ = rig.service_gcs.wait_notice(NOTICE_ENGAGED, 5, since=t_restore)
    rig.wait_setpoint("setpoint after the link is back", 2, since=t_engaged)
    time.sleep(1.0)
    assert len(rig.setpoints(since=t_engaged)) >= 3
    texts = rig.notices(since=t_cut)
    assert NOTICE_REBOOT not in texts, texts
    assert texts.count(NOTICE_ENGAGED) == 1, texts


class SensorInjector:
    """Sends frames to the service's sensors udpin port from the test's own socket, as any
    sender id (pymavlink `rv` encoders), plus raw bytes; counts what it sent per expected drop
    reason."""

    def __init__(self, rv, port: int):
        self.rv = rv
        self.dest = (LOOPBACK, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sent = {}
        self._mavs = {}
        self.rng = random.Random(42)

    def close(self):
        self.sock.close()

    def frame(self, sender, build) -> bytes:
        """The packed frame `build(mav)` from `sender` = (system, component)."""
        mav = self._mavs.get(sender)
        if mav is None:
            mav = self._mavs[sender] = self.rv.MAVLink(None, srcSystem=sender[0],
                                                        srcComponent=sender[1])
        buf = build(mav).pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def raw(self, data: bytes, reason: str) -> None:
        self.sock.sendto(data, self.dest)
        self.sent[reason] = self.sent.get(reason, 0) + 1

    def send(self, sender, build, reason: str) -> None:
        self.raw(self.frame(sender, build), reason)

    def rssi(self, sender, time_usec, rssi_dbm, noise_dbm, reason: str) -> None:
        self.send(sender, lambda m: m.radiovis_rssi_encode(time_usec, rssi_dbm, noise_dbm, 1, 0),
                  reason)

    def detection(self, sender, time_usec, seq, detected, u, v, confidence, reason: str) -> None:
        self.send(sender, lambda m: m.radiovis_detection_encode(
            time_usec, seq, detected, u, v, confidence, 0), reason)

    def burst(self, time_usec: int, seq: int) -> None:
        """One of each kind of bad input."""
        nan, inf = math.nan, math.inf
        # Link level: garbage, a truncated frame, a corrupted CRC.
        self.raw(bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(1, 80))),
                 "malformed")
        good = self.frame(RADIO, lambda m: m.radiovis_rssi_encode(time_usec, -60.0, nan, 1, 0))
        self.raw(good[: len(good) // 2], "malformed")
        self.raw(good[:-1] + bytes([good[-1] ^ 0xFF]), "malformed")
        # Decode level: NaN/infinite and out-of-range fields from the real radio and camera ids.
        t = time_usec
        self.rssi(RADIO, t, nan, nan, "not_finite")
        self.rssi(RADIO, t, -60.0, inf, "not_finite")
        self.rssi(RADIO, t, 20.0, nan, "out_of_range")
        self.rssi(RADIO, t, -200.0, nan, "out_of_range")
        self.detection(CAMERA, t, seq, 1, nan, 0.5, 0.9, "not_finite")
        self.detection(CAMERA, t, seq, 1, 0.5, 0.5, inf, "not_finite")
        self.detection(CAMERA, t, seq, 1, 1.5, 0.5, 0.9, "out_of_range")
        self.detection(CAMERA, t, seq, 7, 0.5, 0.5, 0.9, "out_of_range")
        self.detection(CAMERA, t, seq, 1, 0.5, 0.5, 1.5, "out_of_range")
        # Gate level: well-formed frames from an unknown system (one that would be a detection).
        stranger = 42
        self.rssi((stranger, RADIO[1]), t, -40.0, nan, "unknown_source")
        self.detection((stranger, CAMERA[1]), t, seq, 1, 0.5, 0.5, 0.9, "unknown_source")
        self.send((stranger, CAMERA[1]), lambda m: m.heartbeat_encode(
            MAV_TYPE_CAMERA, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE), "unknown_source")


def test_bad_sensor_input_is_dropped_and_counted(sitl_rig, rv):
    """Garbage bytes, NaN and out-of-range RADIOVIS_RSSI / RADIOVIS_DETECTION and frames from
    an unknown system, injected into the service's sensors link from another socket beside the
    SITL's stream, leave the service running and engaged, its estimates finite and inside the
    geofence, and are counted in its status line: the garbage as malformed, and every frame as
    unknown_peer, since the sensors link (udpin) answers and accepts only the SITL, the first
    peer whose frames passed its checks (the per-field reasons are reached only from an
    accepted peer; the Rust loopback tests check them). SIGTERM then exits 0. (The ArduPilot
    auto start before it announces only "auto start" and "engaged".)"""
    rig = sitl_rig(auto_start=True)
    rig.wait_engaged_airborne()
    assert rig.notices() == [NOTICE_AUTO_START, NOTICE_ENGAGED], rig.notices()
    before = status_lines(rig.service.output())
    assert before, "no status line before the injection"
    injected_reasons = ("malformed", "not_finite", "out_of_range", "unknown_source")
    counted_reasons = ("malformed", "unknown_peer")
    assert not any(before[-1].dropped.get(r) for r in counted_reasons), before[-1]

    inj = SensorInjector(rv, rig.service_sensors_port)
    try:
        t_start = time.monotonic()
        seq = 1_000_000
        while time.monotonic() - t_start < 3.0:
            seq += 1
            inj.burst(int(time.time() * 1e6), seq)
            time.sleep(0.05)
    finally:
        inj.close()
    t_end = time.monotonic()
    assert set(inj.sent) == set(injected_reasons) and min(inj.sent.values()) > 10, inj.sent
    assert rig.service.alive(), rig.describe()

    # Still estimating (one per SITL camera frame) and still engaged.
    wait_until(lambda: len(rig.estimates(since=t_end)) >= 3, 5, "estimates after the injection")
    check_estimates(rig.estimates())
    assert not rig.notices(since=t_start), f"notices during the injection: {rig.notices()}"
    rig.wait_setpoint("setpoint after the injection", 2, since=t_end)

    # Every injected input counted (the SITL's own stream adds none of these): garbage bytes
    # as malformed, every frame from the stranger's socket as unknown_peer.
    # The service logs with tracing's default writer, stdout (the SITL logs on stderr).
    frames = sum(n for r, n in inj.sent.items() if r != "malformed")
    expected = {"malformed": inj.sent["malformed"], "unknown_peer": frames}

    def counted():
        lines = status_lines(rig.service.output())
        last = lines[-1] if lines else None
        if last and all(last.dropped.get(r, 0) >= n for r, n in expected.items()):
            return last
        return None

    last = wait_until(counted, 5, f"a status line counting {expected}")
    assert {r: last.dropped.get(r, 0) for r in expected} == expected, (last.dropped, expected)
    assert not any(last.dropped.get(r) for r in ("not_finite", "out_of_range", "unknown_source")), last
    assert last.phase == "engaged", last

    # SIGTERM: exit 0 after a hold setpoint, the gimbal release and a notice.
    t_stop = time.monotonic()
    assert rig.service.stop(timeout=5) == 0, rig.describe()
    rig.service_gcs.wait_notice(NOTICE_SHUTDOWN, 1, since=t_stop)
    rig.wait_setpoint("hold setpoint on shutdown", 1, since=t_stop)
    _, release = rig.ap_relay.wait(
        DOWN, "gimbal release on shutdown", 1, kind="COMMAND_LONG", src=SERVICE, since=t_stop,
        where=lambda m: m.command == MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE)
    assert (release.param1, release.param2) == (-3, -3), release


def test_px4_auto_start_announces_only_auto_start_then_engaged(sitl_rig):
    """With --auto-start on PX4 the service's phase notices are "auto start", "climbing to the
    search altitude" (OFFBOARD from PX4's take-off altitude) and "engaged": it never tells the
    operator it is in standby while it is arming the vehicle itself (the ArduPilot auto start,
    checked above, does not either)."""
    rig = sitl_rig(**PX4_AUTO_START)
    rig.service_gcs.wait_notice(NOTICE_ENGAGED, 20)
    assert rig.notices() == [NOTICE_AUTO_START, "radiovis: climbing to the search altitude",
                             NOTICE_ENGAGED], rig.notices()
