"""The golden frames of tests/fixtures/golden_frames.toml from the pymavlink side: pymavlink
packs each message (with the stated header, fields and signing) to exactly the fixture's bytes,
and parses the bytes back to the stated header and fields. The Rust side, which parses the same
bytes and writes them back, is tests/golden_frames.rs.
"""
import tomllib

import pytest

from conftest import REPO

FIXTURE = REPO / "tests" / "fixtures" / "golden_frames.toml"

with FIXTURE.open("rb") as f:
    FRAMES = tomllib.load(f)["frame"]

golden = pytest.mark.parametrize("g", FRAMES, ids=[g["name"] for g in FRAMES])


def signed_mav(rv, g, sys_id, comp_id):
    """A pymavlink MAVLink object with the frame's signing settings, if it has any."""
    mav = rv.MAVLink(None, srcSystem=sys_id, srcComponent=comp_id)
    signing = g.get("signing")
    if signing:
        mav.signing.secret_key = bytes.fromhex(signing["key"])
        mav.signing.link_id = signing["link_id"]
        mav.signing.timestamp = signing["timestamp"]
    return mav


@golden
def test_pymavlink_packs_the_golden_bytes(rv, g):
    mav = signed_mav(rv, g, g["system_id"], g["component_id"])
    mav.signing.sign_outgoing = "signing" in g
    mav.seq = g["sequence"]
    msg = getattr(rv, f"MAVLink_{g['message'].lower()}_message")(**g["fields"])
    buf = msg.pack(mav, force_mavlink1=g["mavlink"] == 1)
    assert buf.hex() == g["hex"]


@golden
def test_pymavlink_parses_the_golden_fields(rv, g):
    parser = signed_mav(rv, g, 255, 0)
    msgs = parser.parse_buffer(bytes.fromhex(g["hex"])) or []
    assert [m.get_type() for m in msgs] == [g["message"]]
    m = msgs[0]
    assert (m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (
        g["system_id"], g["component_id"], g["sequence"],
    )
    assert m.get_signed() == ("signing" in g)
    assert {k: getattr(m, k) for k in g["fields"]} == g["fields"]
