"""The real `radiovis` binary driven by a pymavlink autopilot and camera on loopback UDP.

- the service's HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, component 191) reaches the GCS side;
- armed in GUIDED with a position, it streams SET_POSITION_TARGET_LOCAL_NED (>= 2 Hz) and,
  after DO_GIMBAL_MANAGER_CONFIGURE is acknowledged, GIMBAL_MANAGER_SET_ATTITUDE;
- every RADIOVIS_DETECTION gives a RADIOVIS_ESTIMATE on the sensors link;
- a mode change to LOITER stops the setpoints within 1 s; GUIDED resumes them;
- SIGTERM: a hold setpoint and the gimbal release go out, the process exits 0, and the tlog it
  wrote is readable by `mavutil.mavlink_connection(FILE)`.
Every wait is bounded.
"""
import math
import signal
import socket
import subprocess
import time

import pytest

from conftest import REPO

ARDUPILOT = 3
QUADROTOR = 2
ARMED = 128
CUSTOM = 1
GUIDED = 4
LOITER = 5


def udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    return s


class Peer:
    """A scripted MAVLink peer on one UDP socket: replies to the service's address."""

    def __init__(self, rv, sys_id, comp_id):
        self.sock = udp()
        self.mav = rv.MAVLink(None, srcSystem=sys_id, srcComponent=comp_id)
        self.mav.robust_parsing = True
        self.rx = rv.MAVLink(None, srcSystem=255, srcComponent=0)
        self.rx.robust_parsing = True
        self.peer = None
        self.log = []  # (arrival time, message)

    @property
    def port(self):
        return self.sock.getsockname()[1]

    def send(self, msg, comp=None):
        if self.peer is None:
            return
        old = self.mav.srcComponent
        if comp is not None:
            self.mav.srcComponent = comp
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.srcComponent = old
        self.sock.sendto(buf, self.peer)

    def pump(self, duration):
        end = time.monotonic() + duration
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            self.peer = addr
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.log.append((time.monotonic(), m))

    def of(self, kind, since=0.0):
        return [(t, m) for t, m in self.log if m.get_type() == kind and t >= since]


@pytest.fixture
def service(tmp_path, bin_dir, rv):
    exe = bin_dir / "radiovis"
    if not exe.exists():
        pytest.fail(f"{exe} not found: run `cargo build --release --bins` first")
    ap = Peer(rv, 1, 1)
    cam = Peer(rv, 1, 100)
    tlog = tmp_path / "service.tlog"
    cfg = tmp_path / "service.toml"
    cfg.write_text(
        "[service]\nlog_level = \"warn\"\nstatus_period_s = 100.0\n"
        f"[links]\nautopilot = \"udpout:127.0.0.1:{ap.port}\"\n"
        f"sensors = \"udpout:127.0.0.1:{cam.port}\"\n"
        "[sensors]\nframe_period_s = 0.1\ncamera_timeout_s = 5.0\n"
        "[filter]\nparticles = 500\n"
    )
    proc = subprocess.Popen([str(exe), "--config", str(cfg), "--tlog", str(tlog)], cwd=REPO)
    try:
        yield proc, ap, cam, tlog
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)


def fly(rv, ap, cam, t0, mode, seconds, frames=True):
    """Play the autopilot (heartbeat, position, gimbal status, acks) and the camera."""
    end = time.monotonic() + seconds
    seq = getattr(fly, "seq", 0)
    while time.monotonic() < end:
        now_ms = int((time.monotonic() - t0) * 1000)
        ap.send(ap.mav.heartbeat_encode(QUADROTOR, ARDUPILOT, CUSTOM | ARMED, mode, 4, 3))
        ap.send(ap.mav.local_position_ned_encode(now_ms, 0.0, 0.0, -10.0, 0, 0, 0))
        q = [math.cos(-math.pi / 4), 0.0, math.sin(-math.pi / 4), 0.0]  # pitch -90 deg
        ap.send(ap.mav.gimbal_device_attitude_status_encode(0, 0, now_ms, 16, q, 0, 0, 0, 0),
                comp=154)
        for _, m in ap.of("COMMAND_LONG"):
            if not getattr(m, "_acked", False):
                m._acked = True
                ap.send(ap.mav.command_ack_encode(m.command, 0))
        if frames:
            seq += 1
            cam.send(cam.mav.radiovis_detection_encode(now_ms * 1000, seq, 0, math.nan,
                                                       math.nan, 0.0, 0))
        ap.pump(0.05)
        cam.pump(0.05)
    fly.seq = seq


def test_service_engages_yields_and_shuts_down_cleanly(rv, service):
    proc, ap, cam, tlog = service
    t0 = time.monotonic()
    # The service speaks first (udpout): learn its addresses from its heartbeats.
    deadline = time.monotonic() + 10
    while (ap.peer is None or cam.peer is None) and time.monotonic() < deadline:
        ap.pump(0.05)
        cam.pump(0.05)
    assert ap.peer and cam.peer, "no heartbeat from the service"
    hb = ap.of("HEARTBEAT")[0][1]
    assert hb.type == 18 and hb.get_srcComponent() == 191

    fly(rv, ap, cam, t0, GUIDED, 2.0)
    sp = ap.of("SET_POSITION_TARGET_LOCAL_NED")
    assert len(sp) >= 4, "setpoints while engaged"
    assert all(m.type_mask == 3576 and m.coordinate_frame == 1 for _, m in sp)
    assert all(abs(m.z + 10.0) < 1e-6 for _, m in sp), "at the search altitude"
    configure = [m for _, m in ap.of("COMMAND_LONG") if m.command == 1001]
    assert configure and configure[0].param1 == 1 and configure[0].param2 == 191
    gimbal = ap.of("GIMBAL_MANAGER_SET_ATTITUDE")
    assert gimbal and all(math.isnan(m.angular_velocity_x) for _, m in gimbal)
    estimates = cam.of("RADIOVIS_ESTIMATE")
    assert len(estimates) >= 10 and estimates[-1][1].particles == 500

    # A pilot switches to LOITER: the setpoints stop within 1 s.
    switch = time.monotonic()
    fly(rv, ap, cam, t0, LOITER, 2.0)
    after = [t for t, _ in ap.of("SET_POSITION_TARGET_LOCAL_NED", since=switch)]
    assert not after or after[-1] - switch < 1.0, f"setpoint {after[-1] - switch:.2f} s after LOITER"
    assert not [t for t in after if t > switch + 1.0]
    # Back in GUIDED: they resume.
    back = time.monotonic()
    fly(rv, ap, cam, t0, GUIDED, 1.0)
    assert ap.of("SET_POSITION_TARGET_LOCAL_NED", since=back), "setpoints resume in GUIDED"

    # SIGTERM: hold, release the gimbal, exit 0.
    stop = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    end = time.monotonic() + 5
    while proc.poll() is None and time.monotonic() < end:
        ap.pump(0.05)
    assert proc.wait(timeout=5) == 0
    ap.pump(0.2)
    release = [m for t, m in ap.of("COMMAND_LONG", since=stop) if m.command == 1001]
    assert release and release[-1].param1 == -3 and release[-1].param2 == -3
    assert ap.of("SET_POSITION_TARGET_LOCAL_NED", since=stop), "hold setpoint on shutdown"

    # The tlog is readable by mavutil with the standard dialect.
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(tlog))
    kinds = {}
    first_ts = None
    while True:
        m = log.recv_match(blocking=False)
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            continue
        first_ts = first_ts or m._timestamp
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    assert kinds.get("HEARTBEAT", 0) >= 2 and kinds.get("SET_POSITION_TARGET_LOCAL_NED", 0) >= 4
    assert kinds.get("LOCAL_POSITION_NED", 0) >= 10, "incoming frames are logged too"
    assert abs(first_ts - time.time()) < 120, "timestamps are wall-clock microseconds"
