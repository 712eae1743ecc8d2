"""Processes, ports and MAVLink peers for the tests that run the real binaries on loopback UDP.

The pieces, wired by `Rig` (one `radiovis` service and one `radiovis-sim sitl` vehicle):

    GCS (MavPeer, udpout) ──────────────────────────────> SITL gcs link (udpin)
    SITL autopilot link (udpout) ──> Relay ──> service autopilot link (udpin)
    SITL sensors link (udpout)   ──> Relay ──> service sensors link (udpin) <── test injector
    service gcs link (udpout) ──────────────> service GCS (MavPeer, udpin)

- `MavPeer`: a pymavlink `mavutil` connection using the ardupilotmega + radiovis dialect,
  with a background reader that timestamps every message (time.monotonic()) and an optional
  1 Hz GCS HEARTBEAT (a udpin peer, such as the SITL's gcs link, answers only after it has
  heard from us).
- `Relay`: forwards datagrams between a udpout peer and a udpin peer, records what it
  forwarded (both directions) and can stop forwarding either direction (a link cut).
- `Proc`: a child process with its stdout/stderr in files, stopped with SIGTERM then SIGKILL.

Every wait has a deadline; every socket is on 127.0.0.1; every port is chosen by the OS.
"""
from __future__ import annotations

import math
import os
import re
import select
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import pytest

LOOPBACK = "127.0.0.1"

# MAVLink constants used by the tests (common.xml / ardupilotmega.xml values).
MAV_TYPE_GENERIC = 0
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_TYPE_GIMBAL = 26
MAV_TYPE_CAMERA = 30
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_BOOT = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_RESULT_ACCEPTED = 0
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE = 1001
MAV_FRAME_LOCAL_NED = 1

# ArduPilot Copter custom modes; PX4 main mode is byte 2 of custom_mode.
ARDUPILOT_GUIDED = 4
ARDUPILOT_LOITER = 5
PX4_MAIN_OFFBOARD = 6

# Ids of the autopilot side (config/sitl.toml [ids], config/default.toml [sensors]).
SYSTEM = 1
AUTOPILOT = (SYSTEM, 1)
GIMBAL = (SYSTEM, 154)
RADIO = (SYSTEM, 25)
CAMERA = (SYSTEM, 100)
SERVICE = (SYSTEM, 191)

# The service's phase notices (src/service/supervisor.rs `Phase::name`, "radiovis: <phase>").
NOTICE_STANDBY = "radiovis: standby"
NOTICE_AUTO_START = "radiovis: auto start"
NOTICE_ENGAGED = "radiovis: engaged"
NOTICE_LINK_LOST = "radiovis: autopilot link lost"
NOTICE_RECHECK = "radiovis: link back, rechecking mode"
NOTICE_REBOOT = "radiovis: autopilot reboot, state reset"
NOTICE_SHUTDOWN = "radiovis: shutting down, holding"

UP = "up"  # udpout peer (SITL) -> udpin peer (service)
DOWN = "down"  # udpin peer (service) -> udpout peer (SITL)

_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def free_udp_ports(n: int) -> list:
    """`n` distinct OS-chosen free UDP ports on loopback (bound together, read and released)
    for children's udpin links."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind((LOOPBACK, 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def wait_until(predicate: Callable[[], object], timeout: float, what: str, poll: float = 0.02):
    """Poll `predicate` until it returns something truthy (returned) or `timeout` s pass."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(poll)


def real_autopilot_file(var: str, what: str) -> Path:
    """The file the environment variable `var` names (`what`: a real autopilot's binary or
    start script). The calling test is skipped when `var` is unset, so CI passes without one
    (docs/deployment.md), and fails when it names no file."""
    path = os.environ.get(var)
    if not path:
        pytest.skip(f"{var} is not set: no real {what} to fly beside "
                    "(see docs/deployment.md; CI runs without it)")
    file = Path(path)
    if not file.is_file():
        pytest.fail(f"{var}={path}: no such file")
    return file


def src_of(msg) -> tuple[int, int]:
    """(system, component) of a received message."""
    return msg.get_srcSystem(), msg.get_srcComponent()


def is_notice(text: str) -> Callable[[object], bool]:
    """Matcher for a STATUSTEXT with exactly `text`."""
    return lambda m: m.get_type() == "STATUSTEXT" and m.text == text


def px4_main_mode(custom_mode: int) -> int:
    """PX4's main mode: byte 2 of HEARTBEAT.custom_mode (sim/src/sitl/vehicle.rs `px4_mode`)."""
    return (custom_mode >> 16) & 0xFF


def armed(heartbeat) -> bool:
    return bool(heartbeat.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


def all_finite(values: Iterable[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def toml_text(sections: dict) -> str:
    """A TOML document from {section: {key: value}} (str, bool, int, float and lists of them;
    a dict inside a section is its sub-table, e.g. [controller.search])."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = []

    def table(prefix: str, body: dict) -> None:
        # A table's own keys first, then its sub-tables (TOML needs them in that order).
        lines.extend(f"{k} = {value(v)}" for k, v in body.items() if not isinstance(v, dict))
        for name, sub in body.items():
            if isinstance(sub, dict):
                lines.append(f"\n[{prefix}{name}]")
                table(f"{prefix}{name}.", sub)

    table("", sections)
    return "\n".join(lines) + "\n"


def merge(base: dict, extra: Optional[dict]) -> dict:
    """`base` with the sections of `extra` merged in (one level deep)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in (extra or {}).items():
        if isinstance(v, dict):
            out.setdefault(k, {}).update(v)
        else:
            out[k] = v
    return out


class _Log:
    """A thread-safe, append-only list of (arrival time, message) with bounded waits."""

    def __init__(self, name: str):
        self.name = name
        self._items: list = []
        self._cond = threading.Condition()

    def append(self, t: float, msg) -> None:
        with self._cond:
            self._items.append((t, msg))
            self._cond.notify_all()

    def extend(self, items: list) -> None:
        if items:
            with self._cond:
                self._items.extend(items)
                self._cond.notify_all()

    def snapshot(self) -> list:
        with self._cond:
            return list(self._items)

    def select(self, kind=None, src=None, since=None, until=None, where=None) -> list:
        """(time, msg) pairs of type `kind` from `src` in [since, until] matching `where`."""
        return [(t, m) for t, m in self.snapshot()
                if _matches(t, m, kind, src, since, until, where)]

    def wait(self, what: str, timeout: float, kind=None, src=None, since=None, where=None):
        """The first (time, msg) matching, waiting up to `timeout` s for it."""
        deadline = time.monotonic() + timeout
        start = 0
        with self._cond:
            while True:
                for i in range(start, len(self._items)):
                    t, m = self._items[i]
                    if _matches(t, m, kind, src, since, None, where):
                        return t, m
                start = len(self._items)
                left = deadline - time.monotonic()
                if left <= 0:
                    seen = sorted({m.get_type() for _, m in self._items})
                    raise AssertionError(
                        f"{self.name}: no {what} within {timeout:.1f} s "
                        f"({len(self._items)} messages seen, types {seen})"
                    )
                self._cond.wait(min(left, 0.1))


def _matches(t, m, kind, src, since, until, where) -> bool:
    if kind is not None and m.get_type() != kind:
        return False
    if src is not None and src_of(m) != tuple(src):
        return False
    if since is not None and t < since:
        return False
    if until is not None and t > until:
        return False
    return where is None or bool(where(m))


class MavPeer:
    """A pymavlink `mavutil` connection (`udpin:HOST:PORT` or `udpout:HOST:PORT`) speaking the
    ardupilotmega + radiovis dialect `rv`, with every received message logged by a reader
    thread. `heartbeat_period` > 0 sends a GCS HEARTBEAT at that period."""

    def __init__(self, rv, spec: str, name: str, source_system: int = 255,
                 source_component: int = 190, heartbeat_period: float = 0.0):
        from pymavlink import mavutil

        self.rv = rv
        self.name = name
        self.conn = mavutil.mavlink_connection(
            spec, source_system=source_system, source_component=source_component)
        # Decode (and send) with the radiovis dialect instead of mavutil's default one.
        self.conn.mav = rv.MAVLink(self.conn, srcSystem=source_system,
                                   srcComponent=source_component)
        self.conn.mav.robust_parsing = True
        self.conn.first_byte = False
        self.log = _Log(name)
        self.bad_data = 0
        self._io = threading.Lock()
        self._stop = threading.Event()
        self._heartbeat_period = heartbeat_period
        self._thread = threading.Thread(target=self._run, name=f"mavpeer-{name}", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """Local UDP port (for a udpin peer: where the other side must send)."""
        return self.conn.port.getsockname()[1]

    @property
    def mav(self):
        """The pymavlink MAVLink object (for *_encode)."""
        return self.conn.mav

    def send(self, msg) -> None:
        with self._io:
            self.conn.mav.send(msg)

    def _run(self) -> None:
        next_heartbeat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._heartbeat_period > 0 and now >= next_heartbeat:
                next_heartbeat = now + self._heartbeat_period
                self.send(self.conn.mav.heartbeat_encode(
                    MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE))
            try:
                ready, _, _ = select.select([self.conn.port], [], [], 0.05)
            except (OSError, ValueError):
                return  # closed
            if not ready:
                continue
            with self._io:
                try:
                    data = self.conn.recv()
                except OSError:
                    continue
                msgs = self.conn.mav.parse_buffer(data) if data else None
            t = time.monotonic()
            good = []
            for m in msgs or []:
                if m.get_type() == "BAD_DATA":
                    self.bad_data += 1
                    continue
                self.conn.post_message(m)
                good.append((t, m))
            self.log.extend(good)

    # Queries and waits on what arrived (see _Log).
    def select(self, kind=None, src=None, since=None, until=None, where=None) -> list:
        return self.log.select(kind, src, since, until, where)

    def wait(self, what: str, timeout: float, kind=None, src=None, since=None, where=None):
        return self.log.wait(what, timeout, kind, src, since, where)

    def wait_notice(self, text: str, timeout: float, since=None):
        """The first STATUSTEXT `text` (after `since`), waiting up to `timeout` s."""
        return self.wait(f"STATUSTEXT {text!r}", timeout, kind="STATUSTEXT", since=since,
                         where=lambda m: m.text == text)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


class Gcs(MavPeer):
    """A ground station on the SITL's gcs link: commands the autopilot and checks the acks."""

    def __init__(self, rv, sitl_gcs_port: int, spec: Optional[str] = None):
        """On the SITL's gcs link (udpin at `sitl_gcs_port`), or on the endpoint `spec`
        (e.g. `udpin:127.0.0.1:PORT` for a real ArduPilot's SERIAL0 udpclient)."""
        super().__init__(rv, spec or f"udpout:{LOOPBACK}:{sitl_gcs_port}", "gcs",
                         heartbeat_period=1.0)

    def command(self, command: int, *params: float, timeout: float = 5.0,
                target=AUTOPILOT) -> int:
        """Send COMMAND_LONG `command` (params 1..7, missing ones 0) to `target` and return the
        COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        sent = time.monotonic()
        self.send(self.mav.command_long_encode(target[0], target[1], command, 0, *p))
        _, ack = self.wait(f"COMMAND_ACK for command {command}", timeout, kind="COMMAND_ACK",
                           src=target, since=sent, where=lambda m: m.command == command)
        me = (self.mav.srcSystem, self.mav.srcComponent)
        assert (ack.target_system, ack.target_component) == me, f"ack not addressed to us: {ack}"
        return ack.result

    def set_mode(self, custom_mode: int, timeout: float = 5.0) -> int:
        """MAV_CMD_DO_SET_MODE with an ArduPilot custom mode."""
        return self.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                            custom_mode, timeout=timeout)

    def arm(self, timeout: float = 5.0) -> int:
        return self.command(MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=timeout)

    def takeoff(self, altitude_m: float, timeout: float = 5.0) -> int:
        return self.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                            altitude_m, timeout=timeout)

    def wait_autopilot(self, what: str, timeout: float, where, since=None):
        """The first autopilot HEARTBEAT matching `where` (after `since`)."""
        return self.wait(what, timeout, kind="HEARTBEAT", src=AUTOPILOT, since=since,
                         where=where)

    def wait_altitude(self, altitude_m: float, timeout: float, since=None):
        """The first LOCAL_POSITION_NED at or above `altitude_m` (z <= -altitude_m)."""
        return self.wait(f"LOCAL_POSITION_NED at {altitude_m} m", timeout,
                         kind="LOCAL_POSITION_NED", src=AUTOPILOT, since=since,
                         where=lambda m: m.z <= -altitude_m)


class Relay:
    """A UDP relay between a udpout peer that sends to `port` (the SITL) and a udpin peer at
    `target_port` (the service). It records every datagram it forwards, per direction, and
    forwards a direction only while `forwarding[direction]` is set."""

    def __init__(self, rv, target_port: int, name: str):
        self.rv = rv
        self.name = name
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the udpout peer
        self.front.bind((LOOPBACK, 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the udpin peer
        self.back.bind((LOOPBACK, 0))
        self.target = (LOOPBACK, target_port)
        self.peer = None  # the udpout peer's address, from its first datagram
        self.forwarding = {UP: True, DOWN: True}
        self._raw = {UP: [], DOWN: []}  # (time, datagram)
        self._lock = threading.Lock()
        self._parsed = {UP: _Log(f"{name} {UP}"), DOWN: _Log(f"{name} {DOWN}")}
        self._parsers = {d: rv.MAVLink(None) for d in (UP, DOWN)}
        for p in self._parsers.values():
            p.robust_parsing = True
        self._done = {UP: 0, DOWN: 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"relay-{name}", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """Where the udpout peer must send."""
        return self.front.getsockname()[1]

    def cut(self, direction: str) -> float:
        """Stop forwarding `direction`; returns the time of the cut."""
        self.forwarding[direction] = False
        return time.monotonic()

    def restore(self, direction: str) -> float:
        """Forward `direction` again; returns the time of the restore."""
        self.forwarding[direction] = True
        return time.monotonic()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            except (OSError, ValueError):
                return
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.front:
                    self.peer = addr
                    direction, out, dest = UP, self.back, self.target
                else:
                    direction, out, dest = DOWN, self.front, self.peer
                if dest is None or not self.forwarding[direction]:
                    continue
                with self._lock:
                    self._raw[direction].append((time.monotonic(), data))
                try:
                    out.sendto(data, dest)
                except OSError:
                    pass  # the other side is not up yet

    def log(self, direction: str) -> _Log:
        """The messages forwarded in `direction` so far, parsed incrementally (call from the
        test's thread only: the parsers are not shared with the relay thread)."""
        with self._lock:
            new = self._raw[direction][self._done[direction]:]
            self._done[direction] += len(new)
        parser = self._parsers[direction]
        items = []
        for t, data in new:
            for m in parser.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    items.append((t, m))
        self._parsed[direction].extend(items)
        return self._parsed[direction]

    def select(self, direction: str, kind=None, src=None, since=None, until=None,
               where=None) -> list:
        return self.log(direction).select(kind, src, since, until, where)

    def wait(self, direction: str, what: str, timeout: float, kind=None, src=None,
             since=None, where=None):
        """Like `_Log.wait`, re-parsing what was forwarded while waiting."""
        def found():
            hits = self.select(direction, kind, src, since, None, where)
            return hits[0] if hits else None

        return wait_until(found, timeout, f"{self.name} {direction}: {what}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.front.close()
        self.back.close()


class Proc:
    """A child process with stdout and stderr in files under `log_dir`."""

    def __init__(self, name: str, argv: list, log_dir: Path):
        self.name = name
        self.argv = [str(a) for a in argv]
        self.stdout_path = log_dir / f"{name}.stdout"
        self.stderr_path = log_dir / f"{name}.stderr"
        env = dict(os.environ, NO_COLOR="1")
        env.pop("RUST_LOG", None)
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.popen = subprocess.Popen(self.argv, stdout=out, stderr=err,
                                          stdin=subprocess.DEVNULL, cwd=log_dir, env=env)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM, then SIGKILL after `timeout` s; returns the exit code (negative: signal)."""
        if self.alive():
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=5)
        return self.popen.returncode

    def kill(self) -> None:
        if self.alive():
            self.popen.kill()
            self.popen.wait(timeout=5)

    def stdout(self) -> str:
        return _ANSI.sub("", self.stdout_path.read_text(errors="replace"))

    def stderr(self) -> str:
        return _ANSI.sub("", self.stderr_path.read_text(errors="replace"))

    def output(self) -> str:
        """stdout and stderr together."""
        return self.stdout() + self.stderr()


@dataclass
class StatusLine:
    """The service's periodic `status` log line (src/service/mod.rs `Core::on_tick`)."""

    phase: str
    frames: int
    dropped: dict = field(default_factory=dict)


_STATUS = re.compile(r'\bstatus phase="(?P<phase>[^"]*)" frames=(?P<frames>\d+).*'
                     r'\bdropped=(?P<dropped>.*)$')


def status_lines(log_text: str) -> list:
    """Every status line in a service log, oldest first."""
    out = []
    for line in log_text.splitlines():
        m = _STATUS.search(line.rstrip())
        if not m:
            continue
        dropped = {}
        if m["dropped"].strip() != "none":
            for pair in m["dropped"].split():
                reason, _, count = pair.partition("=")
                dropped[reason] = int(count)
        out.append(StatusLine(m["phase"], int(m["frames"]), dropped))
    return out


# The service configuration the tests start from (config/default.toml semantics; the service
# accepts partial files, every other field keeps its default).
SERVICE_BASE = {
    "service": {"log_level": "info", "status_period_s": 1.0},
    "filter": {"particles": 1000},
}


# The SITL as the rigs run it unless a test says otherwise: the firmware's boot and GPS fix,
# but an EKF ready 4 s (simulation time) after boot instead of ArduPilot's 40 s, so that tests
# about something else do not wait for it (test_operator.py keeps the 40 s).
SITL_BASE = {"vehicle": {"arm_delay_s": 4.0}}


class _SitlHost:
    """What `Rig` and `SitlOnly` share: the directory of the release binaries (`BUILD` says
    how to build the ones they run), a work directory, and `radiovis-sim sitl` started from a
    sitl.toml written there (autopilot, speed-up and seed; its ground truth in truth.csv)."""

    BUILD = ""

    def __init__(self, bin_dir: Path, work_dir: Path, autopilot: str, speedup: float,
                 seed: int, sitl_config: dict):
        self.bin_dir = Path(bin_dir)
        self.dir = Path(work_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.autopilot = autopilot
        self.speedup = speedup
        self.seed = seed
        self.sitl_config = sitl_config
        self.sim: Optional[Proc] = None

    def _exe(self, name: str) -> Path:
        exe = self.bin_dir / name
        if not exe.exists():
            raise FileNotFoundError(f"{exe} not found: run `{self.BUILD}` first")
        return exe

    def _start_sitl(self, exe: Path, links: dict) -> Proc:
        """Write sitl.toml (the config with these links) and start the SITL from it."""
        toml = self.dir / "sitl.toml"
        toml.write_text(toml_text(merge(self.sitl_config, {"links": links})))
        self.sim = Proc("radiovis-sim", [
            exe, "sitl", "--config", toml, "--speedup", self.speedup, "--seed", self.seed,
            "--autopilot", self.autopilot, "--truth", self.dir / "truth.csv"], self.dir)
        return self.sim


class Rig(_SitlHost):
    """One `radiovis` service and one `radiovis-sim sitl` wired as in the module docstring,
    configured from TOML files in `work_dir`. `start()` returns once the service has heard the
    autopilot; `close()` (always call it) stops everything."""

    BUILD = "cargo build --release --workspace --bins"

    def __init__(self, rv, bin_dir: Path, work_dir: Path, autopilot: str = "ardupilot",
                 speedup: float = 4.0, seed: int = 1, auto_start: bool = False,
                 service: Optional[dict] = None, sitl: Optional[dict] = None):
        super().__init__(bin_dir, work_dir, autopilot, speedup, seed, merge(SITL_BASE, sitl))
        self.rv = rv
        # SITL drops a test expects, per reason, up to a count (see `sitl_rejections`).
        self.tolerated: dict = {}
        self.auto_start = auto_start
        self.service_config = merge(SERVICE_BASE, service)
        (self.service_autopilot_port, self.service_sensors_port,
         self.sitl_gcs_port) = free_udp_ports(3)
        self.ap_relay: Optional[Relay] = None
        self.sensors_relay: Optional[Relay] = None
        self.service_gcs: Optional[MavPeer] = None
        self.gcs: Optional[Gcs] = None
        self.service: Optional[Proc] = None
        self._closeables: list = []

    def start(self, timeout: float = 15.0) -> "Rig":
        radiovis, sim = self._exe("radiovis"), self._exe("radiovis-sim")
        self.ap_relay = self._own(Relay(self.rv, self.service_autopilot_port, "autopilot relay"))
        self.sensors_relay = self._own(Relay(self.rv, self.service_sensors_port, "sensors relay"))
        self.service_gcs = self._own(MavPeer(self.rv, f"udpin:{LOOPBACK}:0", "service gcs"))

        service_cfg = merge(self.service_config, {"links": {
            "autopilot": f"udpin:{LOOPBACK}:{self.service_autopilot_port}",
            "sensors": f"udpin:{LOOPBACK}:{self.service_sensors_port}",
        }})
        service_toml = self.dir / "service.toml"
        service_toml.write_text(toml_text(service_cfg))
        argv = [radiovis, "--config", service_toml,
                "--gcs", f"udpout:{LOOPBACK}:{self.service_gcs.port}",
                "--tlog", self.dir / "service.tlog"]
        if self.auto_start:
            argv.append("--auto-start")
        self.service = Proc("radiovis", argv, self.dir)

        self._start_sitl(sim, {
            "autopilot_link": f"udpout:{LOOPBACK}:{self.ap_relay.port}",
            "sensors_link": f"udpout:{LOOPBACK}:{self.sensors_relay.port}",
            "gcs_link": f"udpin:{LOOPBACK}:{self.sitl_gcs_port}",
        })
        self.gcs = self._own(Gcs(self.rv, self.sitl_gcs_port))

        deadline = time.monotonic() + timeout

        def left() -> float:
            return max(0.1, deadline - time.monotonic())

        self.service_gcs.wait("service HEARTBEAT", left(), kind="HEARTBEAT", src=SERVICE)
        self.gcs.wait("autopilot HEARTBEAT on the SITL gcs link", left(), kind="HEARTBEAT",
                      src=AUTOPILOT)
        # The service has heard the autopilot once it leaves "waiting for autopilot".
        self.service_gcs.wait("the service hearing the autopilot", left(), kind="STATUSTEXT",
                              where=lambda m: m.text in (NOTICE_STANDBY, NOTICE_AUTO_START))
        return self

    def _own(self, thing):
        self._closeables.append(thing)
        return thing

    def setpoints(self, since=None, until=None) -> list:
        """SET_POSITION_TARGET_LOCAL_NED the service sent to the SITL (relay-recorded)."""
        return self.ap_relay.select(DOWN, "SET_POSITION_TARGET_LOCAL_NED", SERVICE, since, until)

    def wait_setpoint(self, what: str, timeout: float, since=None):
        return self.ap_relay.wait(DOWN, what, timeout, kind="SET_POSITION_TARGET_LOCAL_NED",
                                  src=SERVICE, since=since)

    def estimates(self, since=None) -> list:
        """RADIOVIS_ESTIMATE on the service's gcs link."""
        return self.service_gcs.select("RADIOVIS_ESTIMATE", SERVICE, since)

    def notices(self, since=None) -> list:
        """The service's STATUSTEXTs on its gcs link (after `since`), oldest first, without the
        "target detected" notice (it depends on where the hidden target is)."""
        return [m.text for _, m in self.service_gcs.select("STATUSTEXT", SERVICE, since)
                if not m.text.startswith("radiovis: target detected")]

    def fly_guided(self, altitude_m: float = 10.0, timeout: float = 15.0) -> float:
        """As an operator: GUIDED, arm, NAV_TAKEOFF to `altitude_m`; returns once the service is
        engaged and the vehicle is within 1 m of the altitude. Returns the time of the mode
        change."""
        t0 = time.monotonic()
        # As an operator: after the boot (ArduPilot then sets STABILIZE from its mode switch,
        # overwriting an earlier GUIDED).
        self.gcs.wait_autopilot("the autopilot booted", timeout,
                                where=lambda m: m.system_status != MAV_STATE_BOOT)
        assert self.gcs.set_mode(ARDUPILOT_GUIDED) == MAV_RESULT_ACCEPTED, "GUIDED"
        # As an operator: retry ARM while ArduPilot refuses it ("Need Position Estimate").
        wait_until(lambda: self.gcs.arm() == MAV_RESULT_ACCEPTED, timeout, "arming accepted",
                   poll=0.5)
        assert self.gcs.takeoff(altitude_m) == MAV_RESULT_ACCEPTED, "takeoff"
        self.service_gcs.wait_notice(NOTICE_ENGAGED, timeout, since=t0)
        self.gcs.wait_altitude(altitude_m - 1.0, timeout, since=t0)
        return t0

    def wait_engaged_airborne(self, altitude_m: float = 8.0, timeout: float = 20.0) -> float:
        """With auto start: wait for the service's "engaged" notice and the vehicle above
        `altitude_m`; returns the time of the notice."""
        t, _ = self.service_gcs.wait_notice(NOTICE_ENGAGED, timeout)
        self.gcs.wait_altitude(altitude_m, timeout)
        return t

    def describe(self, tail: int = 40) -> str:
        """The tails of both processes' logs (for failure reports)."""
        parts = []
        for p in (self.service, self.sim):
            if p is not None:
                lines = p.output().splitlines()[-tail:]
                parts.append(f"--- {p.name} (exit {p.popen.poll()}) ---\n" + "\n".join(lines))
        return "\n".join(parts)

    def close(self) -> None:
        """Stop both processes (SIGTERM, then SIGKILL) and close every socket."""
        for p in (self.service, self.sim):
            if p is not None:
                try:
                    p.stop(timeout=5)
                finally:
                    p.kill()
        for c in reversed(self._closeables):
            c.close()
        self._closeables.clear()

    def sitl_rejections(self) -> Optional[dict]:
        """What the SITL dropped, per reason, except `unused` (the service's STATUSTEXT and
        estimates), from its final "SITL stopped" line; None if it did not stop cleanly, {} if
        it never started."""
        if self.sim is None:
            return {}
        lines = [line for line in self.sim.stderr().splitlines() if "SITL stopped" in line]
        if not lines:
            return None
        m = re.search(r"\bdropped=(.*)$", lines[-1].rstrip())
        pairs = m[1].split() if m and m[1] != "none" else []
        drops = {r: int(n) for r, _, n in (p.partition("=") for p in pairs)}
        drops.pop("unused", None)
        for reason, allowed in self.tolerated.items():
            if drops.get(reason, 0) <= allowed:
                drops.pop(reason, None)
        return drops

    def close_and_check(self) -> list:
        """`close()`, print the logs' tails (pytest shows them for failed tests) and return
        what went wrong: panics, a SITL that did not stop cleanly on SIGTERM or that rejected
        inputs from the service."""
        self.close()
        print(self.describe())
        problems = self.panics()
        rejected = self.sitl_rejections()
        if rejected is None:
            problems.append("radiovis-sim did not stop cleanly on SIGTERM")
        elif rejected:
            problems.append(f"radiovis-sim rejected inputs from the service: {rejected}")
        return problems

    def panics(self) -> list:
        """Lines where either process panicked."""
        out = []
        for p in (self.service, self.sim):
            if p is not None:
                out += [f"{p.name}: {line}" for line in p.output().splitlines()
                        if "panicked" in line]
        return out


# --- The SITL alone, for third-party ground stations (test_mavsdk.py, test_mavproxy.py) ---


class UdpSink:
    """A bound loopback UDP socket that reads and discards whatever arrives (the SITL's
    autopilot link when no service runs), counting datagrams."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.datagrams = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-sink", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.sock], [], [], 0.05)
                if ready:
                    self.sock.recv(65535)
                    self.datagrams += 1
            except (OSError, ValueError):
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


class SitlOnly(_SitlHost):
    """`radiovis-sim sitl` without the service, for a ground station on its gcs link
    (udpin on an OS-chosen loopback port, `gcs_port`): the autopilot link (with the sensors on
    it) goes to a `UdpSink`. `sitl` is merged into the config ({section: {key: value}}), e.g.
    {"vehicle": {"arm_delay_s": 1.0}}. `start()` returns at once (the link is udpin: it answers
    whoever talks to it first); `close()` (always call it) stops the process."""

    BUILD = "cargo build --release -p radiovis-sim"

    def __init__(self, bin_dir: Path, work_dir: Path, autopilot: str = "ardupilot",
                 speedup: float = 4.0, seed: int = 1, sitl: Optional[dict] = None):
        super().__init__(bin_dir, work_dir, autopilot, speedup, seed, dict(sitl or {}))
        (self.gcs_port,) = free_udp_ports(1)
        self.sink: Optional[UdpSink] = None

    def start(self) -> "SitlOnly":
        exe = self._exe("radiovis-sim")
        self.sink = UdpSink()
        self._start_sitl(exe, {
            "autopilot_link": f"udpout:{LOOPBACK}:{self.sink.port}",
            "sensors_link": "",
            "gcs_link": f"udpin:{LOOPBACK}:{self.gcs_port}",
        })
        return self

    def describe(self, tail: int = 40) -> str:
        if self.sim is None:
            return "radiovis-sim not started"
        lines = self.sim.output().splitlines()[-tail:]
        return f"--- radiovis-sim (exit {self.sim.popen.poll()}) ---\n" + "\n".join(lines)

    def close(self) -> None:
        if self.sim is not None:
            try:
                self.sim.stop(timeout=5)
            finally:
                self.sim.kill()
        if self.sink is not None:
            self.sink.close()
            self.sink = None
