"""python/radiovis_sensors, the package a field team feeds real sensors to the service with,
imported from the working tree (python/ on sys.path; no install step):

- its dialect is generated on first use from src/mavlink/radiovis.xml into a cache keyed by
  the XML's hash (here a fresh one per session), once: a second process reuses it;
- the frames Radio and Camera pack decode field for field in pymavlink (the suite's own
  generated module) and in the Rust link layer (examples/wire_xcheck.rs `decode`), with one
  sequence per component and the SITL's HEARTBEAT values; values the service would drop are
  refused before sending;
- signing: key files in both of the service's formats; the frames are signed, Rust verifies
  them, and the real service with require_signed accepts them and drops unsigned ones;
- the examples send what they say (CSV replay, camera loop with the dummy detector and with a
  user's detector);
- a wheel built from python/, and a wheel built from its sdist, ship radiovis.xml, and the
  installed package generates from it;
- a search: the in-repo SITL's radio and camera readings go through radiovis_sensors (its own
  socket, the service's ids, its own clock and heartbeats) to the real service, which fuses
  them, detects the target within the Monte Carlo's frames and tracks it.
Every wait is bounded; every socket is on 127.0.0.1 with an OS-chosen port.
"""
import csv
import hashlib
import importlib.util
import math
import os
import re
import select
import shutil
import socket
import struct
import subprocess
import sys
import tarfile
import threading
import time
import zipfile

import pytest

from conftest import REPO
from harness import (
    LOOPBACK, SERVICE, UP, Proc, Relay, Rig, free_udp_ports, toml_text, wait_until,
)
from wire import KEY, KEY_HEX, NAN, check_fields, parse_lines, receiver, run_xcheck, same_value

PYTHON_DIR = REPO / "python"
XML = REPO / "src" / "mavlink" / "radiovis.xml"
sys.path.insert(0, str(PYTHON_DIR))

RADIOVIS_CRC_EXTRA = {61500: 50, 61501: 187, 61502: 151}  # src/mavlink/dialect.rs


# ------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="session")
def dialect_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("radiovis-sensors-cache")


@pytest.fixture(scope="session")
def rs(dialect_cache):
    """The package, its dialect generated into this session's own cache."""
    saved = os.environ.get("RADIOVIS_SENSORS_CACHE")
    os.environ["RADIOVIS_SENSORS_CACHE"] = str(dialect_cache)
    try:
        import radiovis_sensors

        assert not list(dialect_cache.iterdir()), "a fresh cache"
        t0 = time.monotonic()
        radiovis_sensors.dialect()
        print(f"radiovis_sensors: dialect generated in {time.monotonic() - t0:.1f} s")
        yield radiovis_sensors
    finally:
        if saved is None:
            os.environ.pop("RADIOVIS_SENSORS_CACHE", None)
        else:
            os.environ["RADIOVIS_SENSORS_CACHE"] = saved


def child_env(dialect_cache, **extra):
    env = dict(os.environ, MAVLINK20="1", RADIOVIS_SENSORS_CACHE=str(dialect_cache))
    env.pop("RADIOVIS_SENSORS_XML", None)
    env.update(extra)
    return env


class Capture:
    """A loopback UDP socket that records every datagram (arrival time, bytes)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.datagrams = []

    @property
    def port(self):
        return self.sock.getsockname()[1]

    def take(self, n, timeout=5.0):
        """Wait for `n` datagrams in all; returns all received so far."""
        deadline = time.monotonic() + timeout
        while len(self.datagrams) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"{len(self.datagrams)} datagrams within {timeout} s, "
                                     f"want {n}")
            self.drain(min(left, 0.1))
        return self.datagrams

    def drain(self, wait=0.0):
        ready, _, _ = select.select([self.sock], [], [], wait)
        while ready:
            data, _ = self.sock.recvfrom(65535)
            self.datagrams.append((time.monotonic(), data))
            ready, _, _ = select.select([self.sock], [], [], 0)
        return self.datagrams

    def close(self):
        self.sock.close()


@pytest.fixture
def capture():
    c = Capture()
    yield c
    c.close()


def parse(rv, datagrams, key=None):
    """Messages as pymavlink (the suite's module) parses the datagrams; with `key`,
    signatures are verified (unsigned frames rejected)."""
    mav = receiver(rv, key)
    out = []
    for _, data in datagrams:
        msgs = mav.parse_buffer(data) or []
        assert len(msgs) == 1, f"one frame per datagram: {msgs}"
        out.extend(msgs)
    return out


def rust_decode(xcheck, tmp_path, datagrams, *args):
    path = tmp_path / f"frames-{len(list(tmp_path.iterdir()))}.bin"
    path.write_bytes(b"".join(d for _, d in datagrams))
    return parse_lines(run_xcheck(xcheck, "decode", path, *args))


# ------------------------------------------------------------------------------------------
# the dialect


def test_dialect_generated_once_in_a_cache_keyed_by_the_xml_hash(
        rs, rv, dialect_cache, monkeypatch):
    from radiovis_sensors import _dialect

    assert rs.xml_path() == XML, "imported from the source tree: the repository's XML"
    path = _dialect.loaded_path()
    digest = hashlib.sha256(XML.read_bytes()).hexdigest()
    assert path.parent.parent == dialect_cache
    assert path.parent.name == f"{digest[:16]}-pymavlink-2.4.50", path
    assert path.name == "radiovis_apm.py" and path == rs.dialect_path()
    assert [p.name for p in dialect_cache.iterdir()] == [path.parent.name], "no leftovers"

    # The same dialect as the suite's (target/pymavlink/radiovis_apm.py): every message, id
    # and CRC extra, the radiovis ones those of the Rust side.
    d = rs.dialect()
    assert d is rs.dialect()
    assert {i: (m.msgname, m.crc_extra) for i, m in d.mavlink_map.items()} == \
        {i: (m.msgname, m.crc_extra) for i, m in rv.mavlink_map.items()}
    assert {i: d.mavlink_map[i].crc_extra for i in RADIOVIS_CRC_EXTRA} == RADIOVIS_CRC_EXTRA
    assert d.WIRE_PROTOCOL_VERSION == "2.0"

    # A second process finds it in the cache and does not generate again.
    mtime = path.stat().st_mtime_ns
    code = ("import time, radiovis_sensors as r; t = time.monotonic(); r.dialect(); "
            "print(r._dialect.loaded_path(), time.monotonic() - t)")
    out = subprocess.run([sys.executable, "-c", code], cwd=PYTHON_DIR, timeout=120,
                         env=child_env(dialect_cache), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    again, seconds = out.stdout.split()
    assert again == str(path) and path.stat().st_mtime_ns == mtime
    print(f"second process: dialect loaded from the cache in {float(seconds):.2f} s")

    # The key follows the XML bytes (and the pymavlink version); an override must exist.
    xml = XML.read_bytes()
    assert _dialect.cache_key(xml, "2.4.50") != _dialect.cache_key(xml + b"\n", "2.4.50")
    assert _dialect.cache_key(xml, "2.4.50") != _dialect.cache_key(xml, "2.4.51")
    monkeypatch.setenv("RADIOVIS_SENSORS_XML", str(dialect_cache / "missing.xml"))
    with pytest.raises(rs.DialectError, match="missing.xml"):
        rs.xml_path()


# ------------------------------------------------------------------------------------------
# frames: pymavlink and Rust


def test_frames_decode_in_pymavlink_and_rust(rs, rv, xcheck, capture, tmp_path):
    link = rs.connect(f"udpout:{LOOPBACK}:{capture.port}", source_system=1)
    try:
        radio = rs.Radio(link, component_id=25, receiver_id=2, beacon_id=0xBEAC0001)
        camera = rs.Camera(link, component_id=100, first_frame_seq=4242)
        assert link.components == {25: 0, 100: 30}
        radio.send(-71.5, time_usec=1_700_000_000_123_456, noise_dbm=-98.25)
        radio.send(-80.125)  # stamped by the link's clock, noise unknown
        camera.send(True, 0.625, 0.375, confidence=0.875, time_usec=1_700_000_000_200_000,
                    class_id=7)
        camera.send(False, time_usec=1_700_000_000_233_333, class_id=7)
        camera.send_box((100, 50, 140, 90), 300, 300, confidence=0.5)  # clock, frame 4244
        radio.heartbeat()
        camera.heartbeat()
        datagrams = list(capture.take(7))

        # What the service would drop is refused, and nothing is sent.
        for bad in (lambda: radio.send(5.0), lambda: radio.send(NAN),
                    lambda: radio.send(-60, noise_dbm=-151.0),
                    lambda: camera.send(True, 1.5, 0.5), lambda: camera.send(True),
                    lambda: camera.send(False, 0.5, 0.5), lambda: camera.send(True, 0.5, 0.5,
                                                                             confidence=2.0),
                    lambda: camera.send(False, frame_seq=-1),
                    lambda: radio.send(-60, time_usec=-5)):
            with pytest.raises(ValueError):
                bad()
        time.sleep(0.1)
        assert len(capture.drain()) == 7, "a refused value sent nothing"
    finally:
        link.close()

    assert all(d[0] == 0xFD and d[2] == 0 for _, d in datagrams), "MAVLink 2, unsigned"
    msgs = parse(rv, datagrams)
    assert [m.get_type() for m in msgs] == [
        "RADIOVIS_RSSI", "RADIOVIS_RSSI", "RADIOVIS_DETECTION", "RADIOVIS_DETECTION",
        "RADIOVIS_DETECTION", "HEARTBEAT", "HEARTBEAT"]
    # One sequence per component.
    assert [(m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) for m in msgs] == [
        (1, 25, 0), (1, 25, 1), (1, 100, 0), (1, 100, 1), (1, 100, 2), (1, 25, 2), (1, 100, 3)]
    r1, r2, hit, miss, box, hb_radio, hb_camera = msgs
    want = [
        (r1, dict(time_usec=1_700_000_000_123_456, rssi_dbm=-71.5, noise_dbm=-98.25,
                  beacon_id=0xBEAC0001, receiver_id=2)),
        (r2, dict(rssi_dbm=-80.125, noise_dbm=NAN, beacon_id=0xBEAC0001, receiver_id=2)),
        (hit, dict(time_usec=1_700_000_000_200_000, frame_seq=4242, detected=1, u=0.625,
                   v=0.375, confidence=0.875, class_id=7)),
        (miss, dict(time_usec=1_700_000_000_233_333, frame_seq=4243, detected=0, u=NAN,
                    v=NAN, confidence=0.0, class_id=7)),
        (box, dict(frame_seq=4244, detected=1, u=120 / 300, v=70 / 300, confidence=0.5,
                   class_id=0)),
    ]
    for m, fields in want:
        check_fields(m, fields)
    # The clock's stamps: monotonic microseconds (since boot), increasing.
    now_us = time.monotonic_ns() // 1000
    assert now_us - 60_000_000 < r2.time_usec < box.time_usec <= now_us
    # HEARTBEATs as the in-repo SITL sends them for its radio and camera.
    for hb, mav_type in ((hb_radio, 0), (hb_camera, 30)):
        check_fields(hb, dict(type=mav_type, autopilot=8, base_mode=0, custom_mode=0,
                              system_status=4, mavlink_version=3))

    # The Rust link layer decodes the same values and accepts every frame.
    items = rust_decode(xcheck, tmp_path, datagrams)
    assert [(i["kind"], i["name"], i["decode"], i["version"], i["signed"]) for i in items] == \
        [("frame", m.get_type(), "ok", "2", "0") for m in msgs], items
    for item, m in zip(items, msgs):
        assert (int(item["sys"]), int(item["comp"]), int(item["seq"])) == \
            (m.get_srcSystem(), m.get_srcComponent(), m.get_seq())
        fields = {k: v for k, v in item.items()
                  if k not in ("kind", "name", "sys", "comp", "seq", "version", "signed",
                               "decode")}
        assert fields, item
        for k, v in fields.items():
            got = getattr(m, k)
            if isinstance(got, float):
                assert same_value(float(v), got), (k, item, m)
            else:
                assert int(v) == got, (k, item, m)


# ------------------------------------------------------------------------------------------
# signing


def key_files(tmp_path):
    files = {
        "raw": KEY,
        "hex": (KEY_HEX + "\n").encode(),
        "HEX": ("  " + KEY_HEX.upper() + "\r\n").encode(),
    }
    paths = {}
    for name, data in files.items():
        paths[name] = tmp_path / f"{name}.key"
        paths[name].write_bytes(data)
    return paths


def test_signing_keys_and_signatures_verified_by_rust(rs, rv, xcheck, capture, tmp_path):
    keys = key_files(tmp_path)
    for path in keys.values():
        assert rs.load_key(path) == KEY
    for bad in (KEY[:31], KEY_HEX[:63].encode(), ("g" + KEY_HEX[1:]).encode(),
                (KEY_HEX[:30] + " " + KEY_HEX[31:]).encode(), b""):
        path = tmp_path / "bad.key"
        path.write_bytes(bad)
        with pytest.raises(ValueError, match="32 raw bytes or 64 hexadecimal"):
            rs.load_key(path)

    link = rs.connect(f"udpout:{LOOPBACK}:{capture.port}", key=keys["hex"], link_id=7)
    try:
        assert link.signing
        radio, camera = rs.Radio(link), rs.Camera(link)
        radio.send(-60.0)
        camera.send(True, 0.5, 0.5, confidence=0.75)
        camera.send(False)
        radio.heartbeat()
        datagrams = list(capture.take(4))
    finally:
        link.close()
    assert all(d[2] & 1 for _, d in datagrams), "every frame has the signed flag"

    signed = parse(rv, datagrams, key=KEY)
    assert [m.get_type() for m in signed] == [
        "RADIOVIS_RSSI", "RADIOVIS_DETECTION", "RADIOVIS_DETECTION", "HEARTBEAT"]
    assert all(m._signed and m._link_id == 7 for m in signed)
    assert [(m.get_srcComponent(), m.get_seq()) for m in signed] == [
        (25, 0), (100, 0), (100, 1), (25, 1)]
    stamps = [struct.unpack("<Q", d[-12:-6] + b"\0\0")[0] for _, d in datagrams]
    assert stamps == sorted(set(stamps)), "signing timestamps increase"
    assert abs(stamps[0] * 1e-5 + 1420070400 - time.time()) < 60, "10 us since 2015"
    assert all(m.get_type() == "BAD_DATA" for m in parse(rv, datagrams, key=b"\x07" * 32))

    strict = rust_decode(xcheck, tmp_path, datagrams, "--key", KEY_HEX, "--require-signed")
    assert [(i["kind"], i.get("name"), i.get("decode"), i.get("signed")) for i in strict] == \
        [("frame", m.get_type(), "ok", "1") for m in signed], strict
    wrong = rust_decode(xcheck, tmp_path, datagrams, "--key", "07" * 32, "--require-signed")
    assert wrong == [{"kind": "dropped", "reason": "unsigned"}] * 4


_STATUS = re.compile(r"\bstatus\b.*\bframes_in=(?P<frames_in>\d+).*\bdropped=(?P<dropped>.*)$")


def service_status(proc) -> list:
    """(frames_in, {reason: count}) of every status line of the service, oldest first."""
    out = []
    for line in proc.output().splitlines():
        m = _STATUS.search(line.rstrip())
        if m:
            pairs = m["dropped"].split() if m["dropped"].strip() != "none" else []
            drops = {r: int(n) for r, _, n in (p.partition("=") for p in pairs)}
            out.append((int(m["frames_in"]), drops))
    return out


def test_service_with_require_signed_takes_the_package_signed_frames(
        rs, bin_dir, tmp_path):
    exe = bin_dir / "radiovis"
    if not exe.exists():
        pytest.fail(f"{exe} not found: run `cargo build --release --workspace --bins` first")
    keys = key_files(tmp_path)
    wrong_key = tmp_path / "wrong.key"
    wrong_key.write_bytes(b"\x07" * 32)
    autopilot_port, sensors_port = free_udp_ports(2)
    cfg = tmp_path / "service.toml"
    cfg.write_text(toml_text({
        "service": {"log_level": "info", "status_period_s": 0.2},
        "links": {"autopilot": f"udpin:{LOOPBACK}:{autopilot_port}",
                  "sensors": f"udpin:{LOOPBACK}:{sensors_port}"},
        "signing": {"key_file": str(keys["raw"]), "require_signed": True},
        "filter": {"particles": 200},
    }))
    proc = Proc("radiovis", [exe, "--config", cfg], tmp_path)
    links = []

    def status():
        return service_status(proc)

    def unsigned_drops():
        return status()[-1][1].get("unsigned", 0) if status() else 0

    try:
        wait_until(lambda: status() or not proc.alive(), 10, "the service's first status")
        assert proc.alive(), proc.output()
        endpoint = f"udpout:{LOOPBACK}:{sensors_port}"

        # Unsigned, then signed with another key: every frame dropped as `unsigned`.
        plain = rs.connect(endpoint)
        links.append(plain)
        for i in range(3):
            rs.Radio(plain).send(-60.0 - i)
        wait_until(lambda: unsigned_drops() >= 3, 5, "3 unsigned drops")
        intruder = rs.connect(endpoint, key=wrong_key)
        links.append(intruder)
        rs.Radio(intruder).send(-61.0)
        rs.Camera(intruder).send(False)
        wait_until(lambda: unsigned_drops() >= 5, 5, "5 unsigned drops")
        frames_before = status()[-1][0]
        assert frames_before == 0, "nothing accepted yet"

        # Signed with the service's key (in the other file format): accepted.
        link = rs.connect(endpoint, key=keys["hex"], link_id=3)
        links.append(link)
        radio, camera = rs.Radio(link, beacon_id=42), rs.Camera(link)
        link.start_heartbeats(period_s=0.5)
        for i in range(3):
            radio.send(-70.0 - i)
            camera.send(i % 2 == 0, 0.5 if i % 2 == 0 else None,
                        0.5 if i % 2 == 0 else None, confidence=0.5 if i % 2 == 0 else 0.0)
            time.sleep(0.05)
        wait_until(lambda: status()[-1][0] >= 6, 5, "6 frames accepted")
        wait_until(lambda: "first RSSI" in proc.output(), 5, "the RSSI reaching the core")
        assert "beacon_id=42" in [ln for ln in proc.output().splitlines()
                                  if "first RSSI" in ln][0]
        port = link.local_address()[1]
        locked = [ln for ln in proc.output().splitlines() if "peer locked" in ln]
        assert len(locked) == 1 and f"{LOOPBACK}:{port}" in locked[0], locked
        assert unsigned_drops() == 5, "no signed frame dropped"
        # The service answers its locked peer with signed frames the package verifies.
        hb = link.recv_match(type="HEARTBEAT", timeout=5)
        assert hb is not None, "no HEARTBEAT from the service"
        assert hb._signed and (hb.get_srcSystem(), hb.get_srcComponent()) == SERVICE
        print(f"require_signed: {status()[-1]}")
    finally:
        for ln in links:
            ln.close()
        code = proc.stop(timeout=5)
        print(proc.output()[-3000:])
    assert code == 0
    assert "panicked" not in proc.output()


# ------------------------------------------------------------------------------------------
# the examples


def load_example(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}",
                                                  PYTHON_DIR / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_example(dialect_cache, capture, name, *args, cwd=None, timeout=60):
    """Run python/examples/NAME.py with a plain interpreter (the example puts python/ on its
    path itself); returns (completed process, datagrams it sent)."""
    proc = subprocess.Popen(
        [sys.executable, str(PYTHON_DIR / "examples" / f"{name}.py"),
         "--connect", f"udpout:{LOOPBACK}:{capture.port}", *map(str, args)],
        cwd=cwd or REPO, env=child_env(dialect_cache), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        while proc.poll() is None:
            assert time.monotonic() < deadline, f"{name} did not finish in {timeout} s"
            capture.drain(0.05)
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    capture.drain(0.2)
    assert proc.returncode == 0, err
    return out, list(capture.datagrams)


def test_replay_rssi_csv_example(rs, rv, dialect_cache, capture):
    walk = REPO / "sim" / "tests" / "data" / "calibration-walk.csv"
    with open(walk) as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    span_s = float(rows[-1]["time_s"]) - float(rows[0]["time_s"])
    speed = 100.0
    out, datagrams = run_example(dialect_cache, capture, "replay_rssi_csv", walk,
                                 "--speed", speed, "--beacon-id", 9, "--no-heartbeat")
    assert f"sent {len(rows)} samples (0 skipped)" in out, out
    msgs = parse(rv, datagrams)
    assert [m.get_type() for m in msgs] == ["RADIOVIS_RSSI"] * len(rows)
    for m, row in zip(msgs, rows):
        check_fields(m, dict(rssi_dbm=float(row["rssi_dbm"]), noise_dbm=NAN, beacon_id=9,
                             receiver_id=0))
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 25)
    stamps = [m.time_usec for m in msgs]
    assert stamps == sorted(set(stamps))
    paced = datagrams[-1][0] - datagrams[0][0]
    assert paced >= 0.9 * span_s / speed, f"{paced:.3f} s for {span_s / speed:.3f} s of CSV"
    print(f"replay at {speed:g}x: {span_s:g} s of samples in {paced:.2f} s")

    # --stamps csv: the CSV's own times; --speed 0: no pacing; the heartbeat on.
    capture.datagrams.clear()
    out, datagrams = run_example(dialect_cache, capture, "replay_rssi_csv", walk,
                                 "--speed", 0, "--stamps", "csv", "--component", 26)
    msgs = [m for m in parse(rv, datagrams) if m.get_type() == "RADIOVIS_RSSI"]
    assert [m.time_usec for m in msgs] == [round(float(r["time_s"]) * 1e6) for r in rows]
    assert all(m.get_srcComponent() == 26 for m in msgs)
    heartbeats = [m for m in parse(rv, datagrams) if m.get_type() == "HEARTBEAT"]
    assert heartbeats and all(m.get_srcComponent() == 26 and m.type == 0 for m in heartbeats)


def test_camera_loop_example(rs, rv, dialect_cache, capture, tmp_path):
    example = load_example("camera_loop")
    detector = example.DummyDetector()
    expected = []
    for _ in range(8):
        boxes, (w, h) = detector()
        box = example.best_box(boxes, 0.5)
        expected.append(None if box is None else rs.box_centre_uv(box[:4], w, h))
    assert expected[3] is None and expected[7] is None and expected[0] is not None

    out, datagrams = run_example(dialect_cache, capture, "camera_loop", "--frames", 8,
                                 "--rate", 0, "--no-heartbeat")
    assert "8 frames (6 hits, 2 misses)" in out, out
    msgs = parse(rv, datagrams)
    assert [m.get_type() for m in msgs] == ["RADIOVIS_DETECTION"] * 8
    for seq, (m, uv) in enumerate(zip(msgs, expected)):
        assert m.frame_seq == seq and m.get_srcComponent() == 100
        if uv is None:
            check_fields(m, dict(detected=0, u=NAN, v=NAN, confidence=0.0))
        else:
            check_fields(m, dict(detected=1, u=uv[0], v=uv[1], confidence=0.9))

    # A user's detector (MODULE:FUNCTION from the working directory), with its capture time.
    (tmp_path / "my_detector.py").write_text(
        "import time\n"
        "def detect():\n"
        "    return [(0, 0, 300, 150), (10, 10, 20, 20)], (300, 300), time.monotonic() - 0.25\n")
    capture.datagrams.clear()
    out, datagrams = run_example(dialect_cache, capture, "camera_loop", "--frames", 3,
                                 "--rate", 20, "--detector", "my_detector:detect",
                                 "--class-id", 4,
                                 cwd=tmp_path)
    msgs = [(t, m) for (t, _), m in zip(datagrams, parse(rv, datagrams))
            if m.get_type() == "RADIOVIS_DETECTION"]
    assert len(msgs) == 3
    for t, m in msgs:
        # The largest box (no scores), its centre; stamped at the detector's capture time.
        check_fields(m, dict(detected=1, u=0.5, v=0.25, confidence=1.0, class_id=4))
        assert t * 1e6 - 5e6 < m.time_usec < t * 1e6 - 0.2e6, (t, m.time_usec)
    assert [m.frame_seq for _, m in msgs] == [0, 1, 2]


# ------------------------------------------------------------------------------------------
# packaging


def _pip(*args, cwd=None, timeout=600):
    r = subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", *args],
                       cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0 and "No matching distribution found for setuptools" in r.stdout + r.stderr:
        pytest.skip("the build backend (setuptools) cannot be fetched: no package index")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def _wheel_xml(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        assert not [n for n in names if n.endswith("radiovis_apm.py")], "nothing generated"
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
        return z.read("radiovis_sensors/radiovis.xml"), meta


def test_wheel_and_sdist_ship_radiovis_xml(rs, dialect_cache, tmp_path):
    # A copy of the two places the build reads (python/ and src/mavlink/radiovis.xml), so
    # that the build leaves nothing in the working tree.
    repo = tmp_path / "repo"
    shutil.copytree(PYTHON_DIR, repo / "python", ignore=shutil.ignore_patterns(
        "build", "dist", "*.egg-info", "__pycache__"))
    (repo / "src" / "mavlink").mkdir(parents=True)
    shutil.copy(XML, repo / "src" / "mavlink" / "radiovis.xml")
    assert not (repo / "python" / "radiovis_sensors" / "radiovis.xml").exists()
    pin = next(line for line in (REPO / "tests" / "pymavlink" / "requirements.txt")
               .read_text().splitlines() if line.startswith("pymavlink=="))

    t0 = time.monotonic()
    _pip("wheel", "--no-deps", "-w", tmp_path / "wheels", repo / "python")
    (wheel,) = (tmp_path / "wheels").glob("radiovis_sensors-*.whl")
    xml, meta = _wheel_xml(wheel)
    assert xml == XML.read_bytes()
    assert f"Requires-Dist: {pin}" in meta, "the suite's pymavlink pin"
    print(f"wheel built in {time.monotonic() - t0:.1f} s")

    # The sdist carries the XML inside the package; a wheel built from it, away from the
    # repository, ships it too.
    t0 = time.monotonic()
    have_setuptools = subprocess.run([sys.executable, "-c", "import setuptools"],
                                     capture_output=True).returncode == 0
    if have_setuptools:
        r = subprocess.run([sys.executable, "setup.py", "-q", "sdist", "-d", tmp_path / "sdist"],
                           cwd=repo / "python", capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        (sdist,) = (tmp_path / "sdist").glob("radiovis*sensors-*.tar.gz")
        with tarfile.open(sdist) as tar:
            members = tar.getnames()
            top = members[0].split("/")[0]
            assert f"{top}/radiovis_sensors/radiovis.xml" in members, members
            tar.extractall(tmp_path / "elsewhere")
        _pip("wheel", "--no-deps", "-w", tmp_path / "wheels-from-sdist",
             tmp_path / "elsewhere" / top)
        (wheel2,) = (tmp_path / "wheels-from-sdist").glob("radiovis_sensors-*.whl")
        assert _wheel_xml(wheel2)[0] == XML.read_bytes()
        print(f"sdist and its wheel built in {time.monotonic() - t0:.1f} s")
    else:
        print("no setuptools in this interpreter: the sdist route is not checked")

    # Installed (no python/ on the path), the package reads its own radiovis.xml and finds the
    # dialect this session generated from the same bytes.
    _pip("install", "--no-deps", "--no-index", "--target", tmp_path / "site", wheel)
    code = ("import radiovis_sensors as r; r.dialect(); "
            "print(r.__file__); print(r.xml_path()); print(r._dialect.loaded_path())")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, timeout=120,
                         env=child_env(dialect_cache, PYTHONPATH=str(tmp_path / "site")),
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    module_file, xml_path, generated = out.stdout.split()
    site = tmp_path / "site" / "radiovis_sensors"
    assert module_file == str(site / "__init__.py")
    assert xml_path == str(site / "radiovis.xml")
    assert generated == str(rs.dialect_path())


# ------------------------------------------------------------------------------------------
# a search through the package

SPEEDUP = 20.0  # the demo world's 100 frames of 3 s: 15 s of wall-clock time
# Drops on the service's sensors side that would mean the package's frames were refused.
SENSOR_DROPS = ("unsigned", "not_finite", "out_of_range", "unknown_source", "duplicate",
                "reordered", "future_timestamp", "wrong_link", "other_beacon", "unknown_peer")


class BridgedRig(Rig):
    """A `Rig` whose sensors relay delivers the SITL's sensor frames to `bridge_port` (the
    test's bridge) instead of to the service: the service hears only the bridge."""

    bridge_port = None

    def _own(self, thing):
        if isinstance(thing, Relay) and thing.name == "sensors relay":
            # Set before the SITL starts, so no datagram goes anywhere else.
            thing.target = (LOOPBACK, self.bridge_port)
        return super()._own(thing)


class SensorBridge:
    """The SITL's radio and camera readings, sent again through radiovis_sensors: a Radio and
    a Camera on one link (its own socket, the service's default ids, the link's monotonic
    clock, 1 Hz heartbeats) to the service's sensors port. Readings only: the SITL's stamps
    and heartbeats are not forwarded. It also reads what the service sends back."""

    def __init__(self, rs, rv, service_port):
        self.rs = rs
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.parser = rv.MAVLink(None)
        self.parser.robust_parsing = True
        self.link = rs.connect(f"udpout:{LOOPBACK}:{service_port}", source_system=1)
        self.camera = rs.Camera(self.link)
        self.radios = {(0, 1): rs.Radio(self.link, receiver_id=0, beacon_id=1)}
        self.from_sitl = []  # (time, message) from the SITL's sensors link
        self.sent = []  # (time, message) sent through the package
        self.back = []  # (time, message) the service sent to the package's link
        self.errors = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._forward, daemon=True),
                         threading.Thread(target=self._read, daemon=True)]

    @property
    def port(self):
        return self.sock.getsockname()[1]

    def start(self):
        self.link.start_heartbeats()
        for t in self._threads:
            t.start()
        return self

    def _radio(self, receiver_id, beacon_id):
        key = (receiver_id, beacon_id)
        if key not in self.radios:
            self.radios[key] = self.rs.Radio(self.link, receiver_id=receiver_id,
                                             beacon_id=beacon_id)
        return self.radios[key]

    def _forward(self):
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.sock], [], [], 0.05)
                if not ready:
                    continue
                data, _ = self.sock.recvfrom(65535)
                for m in self.parser.parse_buffer(data) or []:
                    t = time.monotonic()
                    kind = m.get_type()
                    if kind == "RADIOVIS_RSSI":
                        noise = None if math.isnan(m.noise_dbm) else m.noise_dbm
                        sent = self._radio(m.receiver_id, m.beacon_id).send(
                            m.rssi_dbm, noise_dbm=noise)
                    elif kind == "RADIOVIS_DETECTION":
                        hit = bool(m.detected)
                        sent = self.camera.send(hit, m.u if hit else None,
                                                m.v if hit else None, m.confidence,
                                                frame_seq=m.frame_seq, class_id=m.class_id)
                    else:
                        continue  # HEARTBEATs: the package sends its own
                    self.from_sitl.append((t, m))
                    self.sent.append((time.monotonic(), sent))
            except Exception as e:  # noqa: BLE001 - reported by the test
                if not self._stop.is_set():
                    self.errors.append(repr(e))

    def _read(self):
        while not self._stop.is_set():
            try:
                m = self.link.recv_match(type=["RADIOVIS_ESTIMATE", "HEARTBEAT"], timeout=0.1)
            except Exception as e:  # noqa: BLE001
                if not self._stop.is_set():
                    self.errors.append(repr(e))
                return
            if m is not None:
                self.back.append((time.monotonic(), m))

    def of(self, kind, source=None):
        return [m for _, m in (self.sent if source is None else source)
                if m.get_type() == kind]

    def close(self):
        self._stop.set()
        for t in self._threads:
            if t.ident is not None:
                t.join(timeout=2)
        self.link.close()
        self.sock.close()


@pytest.fixture
def bridged(tmp_path, bin_dir, rv, rs):
    """(rig, bridge) started: the service and the SITL as in `sitl_rig`, the SITL's sensors
    through a SensorBridge. Teardown as `sitl_rig`'s."""
    made = []

    def start(**options):
        rig = BridgedRig(rv, bin_dir, tmp_path / "rig", **options)
        bridge = SensorBridge(rs, rv, rig.service_sensors_port)
        rig.bridge_port = bridge.port
        made.append((rig, bridge))
        bridge.start()
        rig.start()
        return rig, bridge

    yield start
    problems = []
    for rig, bridge in made:
        bridge.close()
        problems += rig.close_and_check()
        problems += [f"bridge: {e}" for e in bridge.errors]
    assert not problems, "\n".join(problems)


def test_search_with_the_sensors_sent_through_the_package(bridged, bin_dir, tmp_path):
    from test_search import TRACKING_BOUND_M, map_errors, read_truth, write_world

    t_start = time.monotonic()
    sitl, service, prediction = write_world(bin_dir, tmp_path / "world")
    predicted = [t for t in prediction["t_d"] if t is not None]
    frames = sitl["max_frames"]
    print(f"world written in {time.monotonic() - t_start:.1f} s")

    rig, bridge = bridged(speedup=SPEEDUP, seed=sitl["seed"], sitl=sitl, service=service)
    t_fly = rig.fly_guided(service["mission"]["altitude_m"])
    sim_s = frames * sitl["detector"]["frame_period_s"]
    wait_until(lambda: not rig.sim.alive(), sim_s / SPEEDUP + 20, "the SITL's last frame")
    assert rig.sim.popen.returncode == 0, rig.describe()
    # Everything the SITL measured went through the package, reading for reading.
    wait_until(lambda: len(bridge.of("RADIOVIS_DETECTION")) >= frames, 5,
               "the bridge forwarding the last frame")
    wait_until(lambda: len(rig.estimates()) >= frames, 5, "the last frame's estimate")
    flown_s = time.monotonic() - t_fly

    from_sitl = bridge.of("RADIOVIS_DETECTION", bridge.from_sitl)
    sent = bridge.of("RADIOVIS_DETECTION")
    assert len(from_sitl) == len(sent) == frames
    for a, b in zip(from_sitl, sent):
        assert (b.frame_seq, b.detected, b.class_id) == (a.frame_seq, a.detected, a.class_id)
        assert same_value(b.u, a.u) and same_value(b.v, a.v) and same_value(b.confidence, a.confidence)
        assert b.get_srcComponent() == 100
    rssi_sitl, rssi_sent = bridge.of("RADIOVIS_RSSI", bridge.from_sitl), bridge.of("RADIOVIS_RSSI")
    assert rssi_sent and len(rssi_sent) == len(rssi_sitl)
    assert all(same_value(b.rssi_dbm, a.rssi_dbm) and b.beacon_id == a.beacon_id
               for a, b in zip(rssi_sitl, rssi_sent))
    stamps = [m.time_usec for _, m in sorted(bridge.sent, key=lambda x: x[0])
              if m.get_type() == "RADIOVIS_DETECTION"]
    assert stamps == sorted(set(stamps)), "the package's clock stamps increase"
    # The SITL's datagrams went to the bridge only (the relay recorded them), and the
    # service's sensors link locked onto the package's socket and kept it.
    relayed = rig.sensors_relay.select(UP, "RADIOVIS_DETECTION")
    assert len(relayed) == frames
    log = rig.service.output().splitlines()
    port = bridge.link.local_address()[1]
    locked = [ln for ln in log if "peer locked" in ln and f":{port}" in ln]
    assert locked, [ln for ln in log if "peer" in ln]
    assert not [ln for ln in log if "peer changed" in ln]

    # The service fused every frame (one RADIOVIS_ESTIMATE each on its GCS link) and its
    # sensors link answered the package with estimates too.
    estimates = [m for _, m in rig.estimates()]
    assert len(estimates) == frames, (len(estimates), frames)
    back = bridge.of("RADIOVIS_ESTIMATE", bridge.back)
    assert len(back) >= frames - 1, f"{len(back)} estimates back on the sensors link"
    assert all(m.get_srcComponent() == SERVICE[1] for m in back)
    assert bridge.of("HEARTBEAT", bridge.back), "the service's HEARTBEAT on the sensors link"

    # Detected: the first frame the SITL's camera saw the target in, as the Monte Carlo
    # predicts for this world, latched by the service from the frame the package sent.
    truth, detected = read_truth(rig, frames)
    t_d = detected[0]
    assert t_d <= max(predicted), (t_d, prediction)
    assert not any(e.detected for e in estimates[:t_d])
    assert all(e.detected and e.first_detection_seq == t_d for e in estimates[t_d:])
    assert back[-1].detected and back[-1].first_detection_seq == t_d

    # Tracked: the MAP estimate against the SITL's ground truth, frame by frame.
    errors, median, worst = map_errors(estimates, truth)

    # No frame of the package's refused on the way in.
    statuses = service_status(rig.service)
    assert statuses, "no status line"
    drops = statuses[-1][1]
    refused = {r: n for r, n in drops.items() if r in SENSOR_DROPS}
    print(f"through radiovis_sensors: {frames} frames ({len(rssi_sent)} RSSI) in "
          f"{flown_s:.1f} s after GUIDED; first detection at frame {t_d} (the Monte Carlo: "
          f"median {prediction['t_d_p50']}, range {min(predicted)}..{max(predicted)}); MAP "
          f"error over the last 50 frames: median {median:.2f} m, max {worst:.2f} m; "
          f"service drops {drops}")
    assert median < TRACKING_BOUND_M, errors
    assert not refused, f"the service refused frames: {refused}"
