"""MAVProxy 1.8.75, driven headless, as the ground station of the in-repo SITL in both
autopilot modes:

    SITL gcs link (udpin) <── MAVProxy --master udpout ── --out udpout ──> pymavlink peer

MAVProxy runs as a child process with its commands written to its stdin (a pipe: its input
thread reads lines from it; `--daemon`/`--non-interactive` would not read commands at all) and
its console read from stdout. The pymavlink peer on MAVProxy's --out sees what MAVProxy
forwards (to check the vehicle's HEARTBEATs and STATUSTEXTs independently of MAVProxy's
printing) and can send through it (PX4's OFFBOARD needs a setpoint stream first, as on the real
vehicle: the peer streams SET_POSITION_TARGET_LOCAL_NED through MAVProxy, as a companion
behind MAVProxy would).

- `link`: no packet lost on a clean loopback link (per-component sequence numbers);
- parameters: MAVProxy's fetch at connect completes ("Received N parameters") and
  `param show WPNAV_SPEED` (PX4: MPC_XY_VEL_MAX) prints a value;
- mode changes by name: ArduPilot GUIDED, BRAKE, LOITER; PX4 POSCTL, LOITER, OFFBOARD (the
  last with the setpoint stream running) — on PX4 MAVProxy's `mode NAME` itself is broken
  (PX4_MODE_NAME_BUG, strict xfail), so the same changes are also typed as
  `long DO_SET_MODE ...` (both autopilots);
- a STATUSTEXT from the autopilot is printed as text ("AP: ...").

One SITL and one MAVProxy per autopilot mode (module-scoped, torn down whatever happened);
every wait has a deadline. Findings: /work/notes/clients.md.
"""
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from harness import (
    AUTOPILOT, LOOPBACK, MAV_FRAME_LOCAL_NED, MavPeer, SitlOnly, px4_main_mode)

pytest.importorskip("MAVProxy", reason="MAVProxy not installed: run scripts/setup-venv.sh")

MODES = ("ardupilot", "px4")
# PX4's ">= 2 Hz setpoints before OFFBOARD" rule runs in sim time: keep the speed-up low.
SPEEDUP = 2.0
SITL_CONFIG = {"vehicle": {"arm_delay_s": 1.0}}
ONLINE_TIMEOUT_S = 20.0  # MAVProxy start (imports) and first autopilot HEARTBEAT
# MAVProxy tries MAVLink FTP for parameters first and falls back to PARAM_REQUEST_LIST when
# that times out (no FTP server in the SITL): allow for both.
PARAMS_TIMEOUT_S = 40.0
POSITION_MASK = 3576  # SET_POSITION_TARGET_LOCAL_NED: position only
PARAM = {"ardupilot": "WPNAV_SPEED", "px4": "MPC_XY_VEL_MAX"}
# (mode name, predicate on the autopilot HEARTBEAT's custom_mode)
MODE_CHANGES = {
    "ardupilot": [("GUIDED", lambda c: c == 4), ("BRAKE", lambda c: c == 17),
                  ("LOITER", lambda c: c == 5)],
    "px4": [("POSCTL", lambda c: px4_main_mode(c) == 3),
            ("LOITER", lambda c: px4_main_mode(c) == 4 and ((c >> 24) & 0xFF) == 3),
            ("OFFBOARD", lambda c: px4_main_mode(c) == 6)],
}


class MavProxy:
    """`mavproxy.py` as a child process (own process group) with its stdin a pipe and its
    console lines collected, timestamped, by a reader thread."""

    def __init__(self, master: str, out: str, work_dir):
        self.work_dir = work_dir
        env = dict(os.environ, HOME=str(work_dir), NO_COLOR="1")
        self.argv = [sys.executable, "-m", "MAVProxy.mavproxy", "--master", master,
                     "--out", out, "--no-state"]
        self.popen = subprocess.Popen(
            self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, cwd=work_dir, env=env, text=True, bufsize=1,
            start_new_session=True)
        self._lines: list = []  # (time, line)
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, name="mavproxy-out", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            with self._cond:
                self._lines.append((time.monotonic(), line.rstrip("\n")))
                self._cond.notify_all()

    def send(self, command: str) -> float:
        """Type `command`; returns the time it was sent."""
        t = time.monotonic()
        self.popen.stdin.write(command + "\n")
        self.popen.stdin.flush()
        return t

    def wait(self, pattern: str, timeout: float, since: float = 0.0):
        """The first console line after `since` matching regex `pattern` (re.search)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for t, line in self._lines:
                    if t >= since:
                        m = rx.search(line)
                        if m:
                            return m
                left = deadline - time.monotonic()
                if left <= 0 or self.popen.poll() is not None:
                    raise AssertionError(
                        f"no MAVProxy line matching {pattern!r} within {timeout:.1f} s "
                        f"(exit {self.popen.poll()}); last lines:\n{self.tail()}")
                self._cond.wait(min(left, 0.1))

    def lines(self, since: float = 0.0) -> list:
        with self._cond:
            return [line for t, line in self._lines if t >= since]

    def tail(self, n: int = 30) -> str:
        with self._cond:
            return "\n".join(line for _, line in self._lines[-n:])

    def close(self) -> None:
        """SIGTERM to its process group, then SIGKILL."""
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGTERM)
                self.popen.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(timeout=5)
            except ProcessLookupError:
                pass
        for stream in (self.popen.stdin, self.popen.stdout):
            try:
                stream.close()
            except OSError:
                pass
        self._thread.join(timeout=2)


class SetpointStream:
    """SET_POSITION_TARGET_LOCAL_NED (hold at 5 m above home) to the autopilot at `rate_hz`
    wall clock from `peer`, in a thread, until stopped."""

    def __init__(self, peer: MavPeer, rate_hz: float = 20.0):
        self.peer = peer
        self.period = 1.0 / rate_hz
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="setpoints", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        boot = time.monotonic()
        while not self._stop.wait(self.period):
            ms = int((time.monotonic() - boot) * 1000)
            self.peer.send(self.peer.mav.set_position_target_local_ned_encode(
                ms, AUTOPILOT[0], AUTOPILOT[1], MAV_FRAME_LOCAL_NED, POSITION_MASK,
                0.0, 0.0, -5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            self.sent += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


class Session:
    """One SITL, one MAVProxy on its gcs link, one pymavlink peer on MAVProxy's --out."""

    def __init__(self, rv, bin_dir, work_dir, autopilot: str):
        self.autopilot = autopilot
        self.sitl = SitlOnly(bin_dir, work_dir, autopilot=autopilot, speedup=SPEEDUP,
                             sitl=SITL_CONFIG)
        self.peer = None
        self.mavproxy = None
        self.t_online = None
        try:
            self.sitl.start()
            self.peer = MavPeer(rv, f"udpin:{LOOPBACK}:0", "mavproxy out",
                                source_system=254, source_component=190)
            self.mavproxy = MavProxy(f"udpout:{LOOPBACK}:{self.sitl.gcs_port}",
                                     f"udpout:{LOOPBACK}:{self.peer.port}", work_dir)
            self.mavproxy.wait(r"online system 1\b", ONLINE_TIMEOUT_S)
            self.t_online = time.monotonic()
        except BaseException:
            self.close()
            raise

    def describe(self) -> str:
        parts = [self.sitl.describe()]
        if self.mavproxy is not None:
            parts.append("--- mavproxy ---\n" + self.mavproxy.tail(60))
        return "\n".join(parts)

    def close(self) -> None:
        try:
            if self.mavproxy is not None:
                self.mavproxy.close()
        finally:
            try:
                if self.peer is not None:
                    self.peer.close()
            finally:
                self.sitl.close()


@pytest.fixture(scope="module", params=MODES)
def session(request, rv, bin_dir, tmp_path_factory):
    s = Session(rv, bin_dir, tmp_path_factory.mktemp(f"mavproxy-{request.param}"),
                request.param)
    try:
        yield s
    finally:
        print(s.describe())
        s.close()


def test_link_reports_no_packet_loss(session):
    """`link` after a few seconds of a clean loopback link: hundreds of packets, 0 lost,
    0.0 % loss (MAVProxy counts gaps in each component's sequence numbers)."""
    mp = session.mavproxy
    time.sleep(max(0.0, session.t_online + 5.0 - time.monotonic()))
    t = mp.send("link")
    m = mp.wait(r"link 1 \w+ \((\d+) packets, .*?(\d+) lost, ([\d.]+)% loss", 5, since=t)
    packets, lost, loss = int(m[1]), int(m[2]), float(m[3])
    assert packets >= 100, m[0]
    assert (lost, loss) == (0, 0.0), m[0]


def test_parameters_loaded(session):
    """MAVProxy's parameter download at connect completes and `param show` prints a value."""
    mp = session.mavproxy
    name = PARAM[session.autopilot]
    m = mp.wait(r"Received (\d+) parameters", PARAMS_TIMEOUT_S)
    assert int(m[1]) >= 1, m[0]
    t = mp.send(f"param show {name}")
    m = mp.wait(rf"\b{name}\s+(\S+)\s*$", 5, since=t)
    value = float(m[1])
    assert math.isfinite(value) and value > 0, m[0]


# MAVProxy's `mode NAME` on PX4: mavproxy_mode passes mode_mapping()[NAME] to
# mavutil.set_mode(); for PX4 that is px4_map's (base_mode, main_mode, sub_mode) tuple, and
# set_mode_px4() (like set_mode_apm(), used when the last HEARTBEAT is not PX4's) unpacks only
# a *name*, so it packs the tuple as a float: "ERROR in command ['POSCTL']: required argument
# is not a float". A client bug (any PX4, whatever its HEARTBEATs), kept visible as a strict
# xfail so that a fixed MAVProxy/pymavlink shows up as XPASS; the SITL side of the same mode
# changes is checked through MAVProxy by test_mode_changes_by_command.
PX4_MODE_NAME_BUG = ("MAVProxy 1.8.75 + pymavlink 2.4.50: `mode NAME` on PX4 hands px4_map's "
                     "tuple to set_mode_px4, which only unpacks names ('required argument is "
                     "not a float')")


def change_modes(session, command_of):
    """Type `command_of(name)` for each of the autopilot's MODE_CHANGES; each must show in
    the autopilot's HEARTBEAT (seen by the peer) and in MAVProxy's "Mode NAME" line, with no
    error printed. PX4: a setpoint stream runs through MAVProxy (from the peer on its --out)
    all along, as PX4 requires before OFFBOARD."""
    mp, peer = session.mavproxy, session.peer
    stream = SetpointStream(peer) if session.autopilot == "px4" else None
    try:
        if stream is not None:
            time.sleep(1.5)  # well over 1 s of sim time of >= 2 Hz setpoints
        for name, is_mode in MODE_CHANGES[session.autopilot]:
            t = mp.send(command_of(name))
            try:
                peer.wait(f"autopilot HEARTBEAT in {name}", 5, kind="HEARTBEAT", src=AUTOPILOT,
                          since=t, where=lambda hb: is_mode(hb.custom_mode))
                mp.wait(rf"\bMode {name}\b", 3, since=t)
            except AssertionError as e:
                raise AssertionError(f"mode {name}: {e}\nMAVProxy since the command:\n"
                                     + "\n".join(mp.lines(since=t))) from None
            errors = [line for line in mp.lines(since=t)
                      if "ERROR" in line or "Unknown mode" in line]
            assert not errors, errors
    finally:
        if stream is not None:
            stream.stop()


class MavproxyPx4ModeBug(AssertionError):
    """The failure PX4_MODE_NAME_BUG describes (and only that one)."""


def test_mode_changes_by_name(session, request):
    """`mode NAME` with MAVProxy's mode table for the vehicle (ArduPilot copter: GUIDED,
    BRAKE, LOITER; PX4: POSCTL, LOITER, OFFBOARD): the autopilot's HEARTBEAT reports each mode
    and MAVProxy prints it. PX4: strict xfail on exactly PX4_MODE_NAME_BUG (any other failure
    fails; a pass is an XPASS, which fails too)."""
    if session.autopilot == "ardupilot":
        change_modes(session, lambda name: f"mode {name}")
        return
    request.applymarker(pytest.mark.xfail(reason=PX4_MODE_NAME_BUG, strict=True,
                                          raises=MavproxyPx4ModeBug))
    t = time.monotonic()
    try:
        change_modes(session, lambda name: f"mode {name}")
    except AssertionError as e:
        printed = session.mavproxy.lines(since=t)
        if any("required argument is not a float" in line for line in printed):
            raise MavproxyPx4ModeBug(str(e)) from e
        raise


def test_mode_changes_by_command(session):
    """The same mode changes typed as `long DO_SET_MODE base custom [sub]` (what PX4 operators
    of this MAVProxy must use): PX4 with px4_map's numbers for POSCTL, LOITER, OFFBOARD (the
    setpoint stream running), ArduPilot with the copter mode numbers; the HEARTBEAT and
    MAVProxy's "Mode NAME" follow."""
    from pymavlink import mavutil

    def command_of(name):
        if session.autopilot == "px4":
            base, main, sub = mavutil.px4_map[name]
            return f"long DO_SET_MODE {base} {main} {sub}"
        number = mavutil.mode_mapping_byname(mavutil.mavlink.MAV_TYPE_QUADROTOR)[name]
        return f"long DO_SET_MODE {mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED} {number}"

    change_modes(session, command_of)


def test_statustext_shown_as_text(session):
    """A STATUSTEXT from the autopilot (here the answer to `arm throttle`, accepted or not) is
    printed by MAVProxy as "AP: <text>"."""
    mp, peer = session.mavproxy, session.peer
    t = mp.send("arm throttle")
    _, text = peer.wait("STATUSTEXT from the autopilot", 5, kind="STATUSTEXT", src=AUTOPILOT,
                        since=t)
    mp.wait(r"AP: " + re.escape(text.text.rstrip("\x00")), 3, since=t)
    mp.send("disarm")
