"""One MAVLink connection shared by the sensor components of a sender, with per-component
sequence numbers, optional MAVLink 2 signing and 1 Hz heartbeats."""
from __future__ import annotations

import os
import select
import threading
import time
from pathlib import Path
from typing import Optional, Union

from . import _dialect
from .clock import MonotonicClock

# MAVLink values (common.xml) the sensor components use in their HEARTBEAT, as the in-repo
# SITL sends them (sim/src/sitl/engine.rs `heartbeats`).
MAV_TYPE_GENERIC = 0
MAV_TYPE_CAMERA = 30
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAVLINK_VERSION = 3


def load_key(path: Union[str, os.PathLike]) -> bytes:
    """A 32-byte signing key from a file, in the formats the service accepts
    (src/mavlink/link/signing.rs `load_key`): exactly 32 raw bytes, or 64 hexadecimal characters
    (surrounding whitespace, such as a final newline, ignored)."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) == 32:
        return data
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        text = ""
    if len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    raise ValueError(f"signing key {path}: expected 32 raw bytes or 64 hexadecimal "
                     f"characters, found {len(data)} bytes")


def _mavutil():
    # pymavlink picks MAVLink 1 or 2 when mavutil is first imported; the frames this package
    # sends are MAVLink 2 whatever it picked (they pack with the generated v2 dialect), and
    # MAVLINK20=1 makes mavutil's own defaults agree.
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil


class Link:
    """A pymavlink connection speaking the ardupilotmega + radiovis dialect.

    `conn` is a pymavlink `mavutil` connection; its `mav` is replaced by the radiovis
    dialect's (system, component, sequence and signing state carried over). Sending is
    thread-safe (`send`); read from one thread only (`recv_match`).
    """

    def __init__(self, conn, source_system: Optional[int] = None,
                 source_component: Optional[int] = None,
                 clock: Optional[MonotonicClock] = None):
        self.dialect = _dialect.dialect()
        old = conn.mav
        system = old.srcSystem if source_system is None else source_system
        component = old.srcComponent if source_component is None else source_component
        if not isinstance(old, self.dialect.MAVLink):
            mav = self.dialect.MAVLink(conn, srcSystem=system, srcComponent=component)
            mav.seq = old.seq
            mav.signing = old.signing  # the same attributes in every generated dialect
            conn.mav = mav
        conn.mav.srcSystem, conn.mav.srcComponent = system, component
        conn.mav.robust_parsing = True
        # mavutil would swap in its own dialect module on the first byte it receives.
        conn.first_byte = False
        self.conn = conn
        self.clock = clock or MonotonicClock()
        self._io = threading.RLock()
        self._seq: dict = {}
        self._components: dict = {}  # component id -> MAV_TYPE, for heartbeats
        self._heartbeat: Optional[Heartbeat] = None

    # -- identity -------------------------------------------------------------------------

    @property
    def mav(self):
        """The pymavlink MAVLink object (the `*_encode` methods build messages)."""
        return self.conn.mav

    @property
    def system_id(self) -> int:
        return self.conn.mav.srcSystem

    @property
    def components(self) -> dict:
        """{component id: MAV_TYPE} of the components registered on this link."""
        return dict(self._components)

    def register(self, component_id: int, mav_type: int) -> None:
        """Declare a component sending on this link (its HEARTBEAT type)."""
        if not 1 <= component_id <= 255:
            raise ValueError(f"component id {component_id}: must be 1..255")
        known = self._components.get(component_id)
        if known is not None and known != mav_type:
            raise ValueError(f"component {component_id} is already registered with "
                             f"MAV_TYPE {known}, not {mav_type}")
        self._components[component_id] = mav_type

    def local_address(self):
        """(host, port) of the local socket for UDP links (a udpout socket has its port only
        after the first send); None for other transports."""
        port = getattr(self.conn, "port", None)
        if port is None or not hasattr(port, "getsockname"):
            return None
        return port.getsockname()

    # -- sending --------------------------------------------------------------------------

    def send(self, msg, component_id: Optional[int] = None):
        """Send `msg` as `component_id` (default: the link's source component), with that
        component's own sequence number (a receiver counts losses per component)."""
        with self._io:
            mav = self.conn.mav
            own = mav.srcComponent
            comp = own if component_id is None else component_id
            mav.srcComponent = comp
            mav.seq = self._seq.get(comp, 0)
            try:
                mav.send(msg)
            finally:
                self._seq[comp] = mav.seq
                mav.srcComponent = own
        return msg

    def heartbeat(self, component_id: int, mav_type: Optional[int] = None):
        """One HEARTBEAT of a sensor component: MAV_TYPE (GENERIC for the radio, CAMERA for
        the camera), autopilot INVALID, base_mode 0, custom_mode 0, state ACTIVE."""
        if mav_type is None:
            mav_type = self._components.get(component_id, MAV_TYPE_GENERIC)
        msg = self.conn.mav.heartbeat_encode(mav_type, MAV_AUTOPILOT_INVALID, 0, 0,
                                             MAV_STATE_ACTIVE, MAVLINK_VERSION)
        return self.send(msg, component_id)

    def heartbeats(self) -> None:
        """One HEARTBEAT of every registered component."""
        for comp, mav_type in list(self._components.items()):
            self.heartbeat(comp, mav_type)

    def start_heartbeats(self, period_s: float = 1.0) -> "Heartbeat":
        """Send the registered components' heartbeats every `period_s` from a daemon thread
        (the first at once) until `stop_heartbeats()` or `close()`."""
        if self._heartbeat is None:
            self._heartbeat = Heartbeat(self, period_s).start()
        return self._heartbeat

    def stop_heartbeats(self) -> None:
        if self._heartbeat is not None:
            self._heartbeat.stop()
            self._heartbeat = None

    # -- signing --------------------------------------------------------------------------

    def setup_signing(self, key: Union[bytes, str, os.PathLike], link_id: int = 0,
                      accept_unsigned: bool = False) -> None:
        """Sign every frame sent from now on (MAVLink 2 signing, pymavlink's
        `mavfile.setup_signing`: timestamp from the wall clock in 10 us units since
        2015-01-01, then +1 per signed frame). `key` is the 32-byte key or a key file
        (`load_key` formats). Incoming frames are then verified too: unsigned or badly
        signed ones are dropped unless `accept_unsigned`."""
        if not isinstance(key, (bytes, bytearray)):
            key = load_key(key)
        if len(key) != 32:
            raise ValueError(f"a signing key has 32 bytes, not {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link id {link_id}: must be 0..255")
        callback = (lambda mav, msg_id: True) if accept_unsigned else None
        with self._io:
            self.conn.setup_signing(bytes(key), sign_outgoing=True,
                                    allow_unsigned_callback=callback, link_id=link_id)

    @property
    def signing(self) -> bool:
        return bool(self.conn.mav.signing.sign_outgoing)

    # -- receiving ------------------------------------------------------------------------

    def recv_match(self, type=None, condition=None, timeout: float = 0.0):
        """The next message received (of `type`, a name or a list of names; matching
        pymavlink's `condition`), waiting up to `timeout` s; None if none arrived."""
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            with self._io:
                m = self.conn.recv_match(type=type, condition=condition, blocking=False)
            if m is not None and m.get_type() != "BAD_DATA":
                return m
            if m is not None:
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            fd = getattr(self.conn, "fd", None)
            if fd is None:
                time.sleep(min(left, 0.01))
            else:
                try:
                    select.select([fd], [], [], min(left, 0.1))
                except (OSError, ValueError):
                    return None

    # -- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the heartbeats and close the connection."""
        self.stop_heartbeats()
        with self._io:
            self.conn.close()

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"Link({getattr(self.conn, 'address', '?')!r}, system={self.system_id}, "
                f"components={sorted(self._components)})")


def as_link(link) -> Link:
    """`link` itself, or a `Link` around a pymavlink connection."""
    return link if isinstance(link, Link) else Link(link)


def connect(device, source_system: int = 1, source_component: int = 0, *,
            key: Union[bytes, str, os.PathLike, None] = None, link_id: int = 0,
            heartbeats: bool = False, heartbeat_period_s: float = 1.0,
            clock: Optional[MonotonicClock] = None, **mavutil_kwargs) -> Link:
    """A `Link` on `device`: a pymavlink connection string ("udpout:HOST:PORT",
    "udpin:HOST:PORT", "tcp:HOST:PORT", "/dev/ttyUSB0" with baud=...) or an existing
    pymavlink connection. `key` (32 bytes or a key file) turns on signing with `link_id`;
    `heartbeats` starts the 1 Hz heartbeat thread for the components created on it later
    (each component registers itself)."""
    if isinstance(device, (str, os.PathLike)):
        conn = _mavutil().mavlink_connection(
            os.fspath(device), source_system=source_system,
            source_component=source_component, **mavutil_kwargs)
        link = Link(conn, source_system, source_component, clock)
    else:
        link = Link(device, source_system, source_component, clock)
    if key is not None:
        link.setup_signing(key, link_id)
    if heartbeats:
        link.start_heartbeats(heartbeat_period_s)
    return link


class Heartbeat:
    """Sends the HEARTBEATs of a link's registered components (or of `components`, a
    {component id: MAV_TYPE}) every `period_s` from a daemon thread. Use `start()`/`stop()`
    or `with Heartbeat(link):`."""

    def __init__(self, link, period_s: float = 1.0, components: Optional[dict] = None):
        if not period_s > 0:
            raise ValueError("period_s must be > 0")
        self.link = as_link(link)
        self.period_s = period_s
        self.components = components
        self.sent = 0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def start(self) -> "Heartbeat":
        """Send the first round now (in the caller's thread), the next ones every period."""
        if self._thread is None:
            self._stop.clear()
            self._beat()
            self._thread = threading.Thread(target=self._run, name="radiovis-heartbeat",
                                            daemon=True)
            self._thread.start()
        return self

    def _beat(self) -> None:
        components = self.components if self.components is not None \
            else self.link.components
        for comp, mav_type in components.items():
            try:
                self.link.heartbeat(comp, mav_type)
                self.sent += 1
            except (OSError, ValueError):
                pass  # closed or not reachable yet: try again next period

    def _run(self) -> None:
        next_t = time.monotonic() + self.period_s
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            self._beat()
            next_t = max(next_t + self.period_s, time.monotonic())

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> "Heartbeat":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
