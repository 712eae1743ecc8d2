"""pymavlink <-> radiovis (Rust) cross-checks of the radiovis MAVLink dialect.

- mavgen generates ardupilotmega + radiovis and all + radiovis (no id collides);
- the radiovis ids are free in the XML the Rust `mavlink` crate was generated from;
- pymavlink encodes every radiovis message (and MAVLink 1, garbage, signed frames) and the Rust
  link layer decodes them (examples/wire_xcheck.rs `decode`);
- Rust encodes every radiovis message and every Command and pymavlink decodes them with the
  exact field values, byte-identical to pymavlink's own packing, signatures verified;
- a live signed UDP exchange with the Rust `Link` (`wire_xcheck serve`).
"""
import math
import os
import re
import socket
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from conftest import REPO
from wire import (
    KEY, KEY_HEX, NAN, check_fields, parse_lines, receiver, run_xcheck, same_value,
)

RADIOVIS_IDS = {61500: "RADIOVIS_RSSI", 61501: "RADIOVIS_DETECTION", 61502: "RADIOVIS_ESTIMATE"}


# ------------------------------------------------------------------------------------------
# helpers


def new_mav(rv, sys_id=1, comp_id=191):
    return rv.MAVLink(None, srcSystem=sys_id, srcComponent=comp_id)


def setup_signing(mav, key=KEY, link_id=7):
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    # A fresh MAVLink object starts at timestamp 0 (only mavutil sets "now"); receivers reject
    # a new stream more than a minute older than their clock. Units: 10 us since 2015-01-01.
    mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)


def pack(mav, msg, **kw):
    buf = msg.pack(mav, **kw)
    mav.seq = (mav.seq + 1) % 256  # pack() does not advance seq (only MAVLink.send() does)
    return buf


def parse_all(rv, buf, key=None):
    """(good messages, number of BAD_DATA) as pymavlink parses `buf`; with `key`, unsigned and
    badly signed frames are rejected."""
    mav = receiver(rv, key)
    good, bad = [], 0
    for m in mav.parse_buffer(buf) or []:
        if m.get_type() == "BAD_DATA":
            bad += 1
        else:
            good.append(m)
    return good, bad


def xml_messages(path: Path, seen=None) -> dict:
    """{id: name} of a MAVLink XML file and every file it <include>s."""
    seen = set() if seen is None else seen
    path = path.resolve()
    if path in seen:
        return {}
    seen.add(path)
    root = ET.parse(path).getroot()
    out = {}
    for inc in root.findall("include"):
        out.update(xml_messages(path.parent / inc.text.strip(), seen))
    for m in root.iter("message"):
        out[int(m.get("id"))] = m.get("name")
    return out


# ------------------------------------------------------------------------------------------
# sample messages (the same values as examples/wire_xcheck.rs)


def rssi(mav, rssi_dbm=-71.5):
    return mav.radiovis_rssi_encode(1_700_000_000_123_456, rssi_dbm, -98.25, 0xBEAC0001, 2)


def detection(mav, hit=True, frame_seq=None, u=0.625, detected=None):
    if hit:
        return mav.radiovis_detection_encode(
            1_700_000_000_200_000, 4242 if frame_seq is None else frame_seq,
            1 if detected is None else detected, u, 0.375, 0.875, 7)
    return mav.radiovis_detection_encode(1_700_000_000_233_333, 4243, 0, NAN, NAN, 0.0, 7)


def estimate(mav):
    return mav.radiovis_estimate_encode(1_700_000_001_000_000, 12.5, -3.25, 13.0, -3.0,
                                        4.0, 0.5, 2.25, 812.5, 345.75, 2000, 4242, 1)


RSSI_FIELDS = dict(time_usec=1_700_000_000_123_456, rssi_dbm=-71.5, noise_dbm=-98.25,
                   beacon_id=0xBEAC0001, receiver_id=2)
HIT_FIELDS = dict(time_usec=1_700_000_000_200_000, frame_seq=4242, detected=1, u=0.625,
                  v=0.375, confidence=0.875, class_id=7)
MISS_FIELDS = dict(time_usec=1_700_000_000_233_333, frame_seq=4243, detected=0, u=NAN, v=NAN,
                   confidence=0.0, class_id=7)
ESTIMATE_FIELDS = dict(time_usec=1_700_000_001_000_000, mean_n_m=12.5, mean_e_m=-3.25,
                       map_n_m=13.0, map_e_m=-3.0, cov_nn=4.0, cov_ne=0.5, cov_ee=2.25,
                       n_eff=812.5, energy_used_m=345.75, particles=2000,
                       first_detection_seq=4242, detected=1)
H = math.sqrt(0.5)


def command_long(command, *params):
    return ("COMMAND_LONG", dict(target_system=1, target_component=1, command=command,
                                 confirmation=0, **{f"param{i + 1}": p for i, p in
                                                    enumerate(params)}))


# What `wire_xcheck encode` writes (unsigned part), in order.
FROM_RUST = [
    ("RADIOVIS_RSSI", RSSI_FIELDS),
    ("RADIOVIS_DETECTION", HIT_FIELDS),
    ("RADIOVIS_DETECTION", MISS_FIELDS),
    ("RADIOVIS_ESTIMATE", ESTIMATE_FIELDS),
    ("HEARTBEAT", dict(type=18, autopilot=8, base_mode=0, custom_mode=0, system_status=4,
                       mavlink_version=3)),
    ("SET_POSITION_TARGET_LOCAL_NED",
     dict(time_boot_ms=1234, target_system=1, target_component=1, coordinate_frame=1,
          type_mask=3576, x=10.5, y=-3.25, z=-10.0, vx=0.0, vy=0.0, vz=0.0, afx=0.0, afy=0.0,
          afz=0.0, yaw=0.0, yaw_rate=0.0)),
    ("GIMBAL_MANAGER_SET_ATTITUDE",
     dict(target_system=1, target_component=1, flags=16, gimbal_device_id=0,
          q=[H, 0.0, -H, 0.0], angular_velocity_x=NAN, angular_velocity_y=NAN,
          angular_velocity_z=NAN)),
    command_long(1001, 1.0, 191.0, -1.0, -1.0, 0.0, 0.0, 0.0),
    command_long(1001, -3.0, -3.0, -1.0, -1.0, 0.0, 0.0, 0.0),
    command_long(176, 1.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    command_long(176, 1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    command_long(400, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    command_long(22, 0.0, 0.0, 0.0, NAN, NAN, NAN, 10.0),
    command_long(20, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    command_long(511, 285.0, 100000.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    ("STATUSTEXT", dict(severity=6, text="radiovis: target detected", id=0, chunk_seq=0)),
    ("NAMED_VALUE_FLOAT", dict(time_boot_ms=99, name="n_eff", value=812.5)),
]


# ------------------------------------------------------------------------------------------
# generation and ids


def test_mavgen_modules_and_crc_extra(rv, rv_all, generated):
    for module in (rv, rv_all):
        for mid, name in RADIOVIS_IDS.items():
            assert getattr(module, f"MAVLINK_MSG_ID_{name}") == mid
            assert module.mavlink_map[mid].msgname == name
    # CRC_EXTRA agrees with the Rust side (src/mavlink/dialect.rs test crc_extra_matches_pymavlink).
    assert {mid: rv.mavlink_map[mid].crc_extra for mid in RADIOVIS_IDS} == {
        61500: 50, 61501: 187, 61502: 151}
    assert rv.MAVLINK_MSG_ID_HEARTBEAT == 0 and rv.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS == 285
    assert "ICAROUS_HEARTBEAT" in {m.msgname for m in rv_all.mavlink_map.values()}
    standalone = generated["radiovis"].read_text()
    assert "MAVLINK_MSG_ID_RADIOVIS_ESTIMATE = 61502" in standalone


def test_ids_free_in_pymavlink_all():
    from pymavlink.dialects.v20 import all as pym_all  # the module pymavlink ships

    names = {m.msgname: mid for mid, m in pym_all.mavlink_map.items()}
    for mid, name in RADIOVIS_IDS.items():
        assert mid not in pym_all.mavlink_map, f"{mid} is {pym_all.mavlink_map[mid].msgname}"
        assert name not in names


def mavlink_crate_definitions():
    """message_definitions/v1.0 of the `mavlink` crate version in Cargo.lock, from cargo's
    registry source cache (no network)."""
    lock = (REPO / "Cargo.lock").read_text()
    version = re.search(r'name = "mavlink"\nversion = "([^"]+)"', lock)
    if version is None:
        pytest.fail("no mavlink package in Cargo.lock")
    cargo_home = Path(os.environ.get("CARGO_HOME", Path.home() / ".cargo"))
    found = sorted(cargo_home.glob(
        f"registry/src/*/mavlink-{version[1]}/mavlink/message_definitions/v1.0"))
    if not found:
        pytest.skip(f"mavlink {version[1]} sources not in {cargo_home}/registry (vendored?)")
    return found[0]


def test_ids_free_in_rust_crate_definitions():
    defs = mavlink_crate_definitions()
    ours = xml_messages(REPO / "src" / "mavlink" / "radiovis.xml")
    assert ours == RADIOVIS_IDS
    for dialect in ("ardupilotmega", "common", "all"):
        theirs = xml_messages(defs / f"{dialect}.xml")
        assert len(theirs) > 100
        clash = {mid: theirs[mid] for mid in ours if mid in theirs}
        assert not clash, f"radiovis ids used in the crate's {dialect}.xml: {clash}"
        assert not set(ours.values()) & set(theirs.values())


# ------------------------------------------------------------------------------------------
# pymavlink -> Rust


def python_frames(rv):
    """Frames as pymavlink writes them and what the Rust decoder must make of each, without a
    key and with the key + require_signed."""
    radio, camera, gcs = new_mav(rv, 1, 158), new_mav(rv, 1, 100), new_mav(rv, 255, 190)
    ap = new_mav(rv, 1, 1)
    hb = ap.heartbeat_encode(rv.MAV_TYPE_QUADROTOR, rv.MAV_AUTOPILOT_ARDUPILOTMEGA,
                             rv.MAV_MODE_FLAG_SAFETY_ARMED | rv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                             4, rv.MAV_STATE_ACTIVE, 3)
    spare = new_mav(rv, 1, 158)
    truncated = pack(spare, rssi(spare))[:-4]
    plan = [
        # (bytes, unsigned-run expectation, strict-run expectation)
        (pack(radio, rssi(radio)), ("RADIOVIS_RSSI", "ok"), "unsigned"),
        (pack(camera, detection(camera)), ("RADIOVIS_DETECTION", "ok"), "unsigned"),
        (pack(camera, detection(camera, hit=False)), ("RADIOVIS_DETECTION", "ok"), "unsigned"),
        (pack(gcs, estimate(gcs)), ("RADIOVIS_ESTIMATE", "unused"), "unsigned"),
        (pack(ap, hb), ("HEARTBEAT", "ok"), "unsigned"),
        (pack(ap, hb, force_mavlink1=True), ("HEARTBEAT", "ok", "1"), "unsigned"),
        (b"\x00garbage\xfd\x05", "malformed", "malformed"),
        (pack(radio, rssi(radio, rssi_dbm=5.0)), ("RADIOVIS_RSSI", "out_of_range"), "unsigned"),
        # (a run of bad bytes counts once, so a valid frame separates these two)
        (truncated, "malformed", "malformed"),
        (pack(camera, detection(camera, u=NAN)), ("RADIOVIS_DETECTION", "not_finite"), "unsigned"),
        (pack(camera, detection(camera, detected=2)), ("RADIOVIS_DETECTION", "out_of_range"),
         "unsigned"),
    ]
    setup_signing(radio)
    setup_signing(camera)
    plan += [
        (pack(radio, rssi(radio)), ("RADIOVIS_RSSI", "ok"), ("RADIOVIS_RSSI", "ok")),
        (pack(camera, detection(camera)), ("RADIOVIS_DETECTION", "ok"),
         ("RADIOVIS_DETECTION", "ok")),
    ]
    return plan


def expect(items, plan_column, signed):
    assert len(items) == len(plan_column), "\n".join(map(str, items))
    for item, want in zip(items, plan_column):
        if isinstance(want, str):
            assert item == {"kind": "dropped", "reason": want}, item
            continue
        name, verdict, *version = want
        assert item["kind"] == "frame", item
        assert (item["name"], item["decode"]) == (name, verdict), item
        assert item["version"] == (version[0] if version else "2"), item
        assert item["signed"] == ("1" if signed else "0"), item


def test_python_to_rust(rv, xcheck, tmp_path):
    plan = python_frames(rv)
    path = tmp_path / "py_frames.bin"
    path.write_bytes(b"".join(p[0] for p in plan))

    items = parse_lines(run_xcheck(xcheck, "decode", path))
    expect(items, [p[1] for p in plan], signed=False)
    # Field values decoded by Rust are pymavlink's.
    by_seq = [i for i in items if i["kind"] == "frame"]
    rs = by_seq[0]
    assert (rs["sys"], rs["comp"], rs["seq"]) == ("1", "158", "0")
    for k, v in RSSI_FIELDS.items():
        assert same_value(float(rs[k]) if isinstance(v, float) else int(rs[k]), v), (k, rs)
    for item, fields in ((by_seq[1], HIT_FIELDS), (by_seq[2], MISS_FIELDS),
                         (by_seq[3], ESTIMATE_FIELDS)):
        for k, v in fields.items():
            got = float(item[k]) if isinstance(v, float) else int(item[k])
            assert same_value(got, v), (k, item)
    hb = by_seq[4]
    assert (hb["type"], hb["autopilot"], hb["base_mode"], hb["custom_mode"]) == ("2", "3", "129", "4")

    # With the key and require_signed only the two pymavlink-signed frames get through.
    strict = parse_lines(run_xcheck(xcheck, "decode", path, "--key", KEY_HEX, "--require-signed"))
    expect(strict, [p[2] for p in plan], signed=True)
    # With the key but unsigned allowed: everything parses, the signed two verify.
    lax = parse_lines(run_xcheck(xcheck, "decode", path, "--key", KEY_HEX))
    assert [i.get("signed") for i in lax if i["kind"] == "frame"][-2:] == ["1", "1"]
    assert len(lax) == len(plan)
    # A wrong key rejects the signed frames.
    wrong = parse_lines(run_xcheck(xcheck, "decode", path, "--key", "07" * 32))
    assert wrong[-2:] == [{"kind": "dropped", "reason": "unsigned"}] * 2


# ------------------------------------------------------------------------------------------
# Rust -> pymavlink


def test_rust_to_python(rv, xcheck, tmp_path):
    path = tmp_path / "rust_frames.bin"
    run_xcheck(xcheck, "encode", path, "--key", KEY_HEX)
    buf = path.read_bytes()

    got, bad = parse_all(rv, buf)
    assert bad == 0
    assert len(got) == len(FROM_RUST) + 2
    for i, (m, (name, fields)) in enumerate(zip(got, FROM_RUST)):
        assert m.get_type() == name, (i, m)
        assert (m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (1, 191, i)
        check_fields(m, fields)
        # pymavlink packs the same message to the same bytes.
        mav = new_mav(rv)
        mav.seq = i
        assert m.pack(mav) == m.get_msgbuf(), f"{name}: bytes differ from pymavlink's packing"
        assert m.get_header().incompat_flags == 0
    # The last two are signed (link id 5) and verify with the key; unsigned ones then fail.
    signed = got[-2:]
    assert [m.get_type() for m in signed] == ["RADIOVIS_RSSI", "RADIOVIS_ESTIMATE"]
    assert all(m.get_header().incompat_flags & 1 for m in signed)
    check_fields(signed[0], RSSI_FIELDS)
    check_fields(signed[1], ESTIMATE_FIELDS)
    with_key, rejected = parse_all(rv, buf, key=KEY)
    assert [m.get_type() for m in with_key] == ["RADIOVIS_RSSI", "RADIOVIS_ESTIMATE"]
    assert all(m._signed and m._link_id == 5 for m in with_key)
    assert rejected == len(FROM_RUST)
    wrong, _ = parse_all(rv, buf, key=b"\x07" * 32)
    assert wrong == []


# ------------------------------------------------------------------------------------------
# live UDP with signing


def test_live_udp_signed_exchange(rv, xcheck):
    proc = subprocess.Popen(
        [str(xcheck), "serve", "--key", KEY_HEX, "--require-signed", "--seconds", "10"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline().split()
        assert first[:1] == ["listening"], f"no listening line: {first} {proc.stderr.read()}"
        host, port = first[1].rsplit(":", 1)
        server = (host, int(port))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(5)
        sock.bind(("127.0.0.1", 0))

        radio, camera, intruder = new_mav(rv, 1, 158), new_mav(rv, 1, 100), new_mav(rv, 1, 101)
        sock.sendto(pack(radio, rssi(radio)), server)  # unsigned: dropped, no reply
        setup_signing(radio, link_id=1)
        setup_signing(camera, link_id=2)
        setup_signing(intruder, key=b"\x09" * 32, link_id=3)

        def reply():
            data, _ = sock.recvfrom(65536)
            msgs, bad = parse_all(rv, data, key=KEY)
            assert bad == 0 and len(msgs) == 1, (msgs, bad)
            m = msgs[0]
            assert m._signed and (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
            return m

        sock.sendto(pack(radio, rssi(radio)), server)
        m = reply()
        assert m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "rssi" and m.value == -71.5

        sock.sendto(pack(intruder, detection(intruder)), server)  # wrong key: dropped
        sock.sendto(pack(camera, detection(camera)), server)
        m = reply()
        assert m.get_type() == "RADIOVIS_ESTIMATE"
        check_fields(m, dict(ESTIMATE_FIELDS, time_usec=1_700_000_000_200_000))

        sock.sendto(pack(camera, detection(camera, frame_seq=0xFFFFFFFF)), server)  # stop
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    items = parse_lines(out)
    summary = [(i["kind"], i.get("reason") or i["name"], i.get("signed")) for i in items]
    assert summary == [
        ("dropped", "unsigned", None),
        ("frame", "RADIOVIS_RSSI", "1"),
        ("dropped", "unsigned", None),
        ("frame", "RADIOVIS_DETECTION", "1"),
        ("frame", "RADIOVIS_DETECTION", "1"),
    ], out
