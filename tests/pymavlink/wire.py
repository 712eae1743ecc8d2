"""What test_dialect.py and test_sensors_package.py share: the signing key of the cross-checks,
field comparisons at MAVLink's float32 precision, a pymavlink receiver, and the Rust side of
the cross-check (examples/wire_xcheck.rs) run and its output parsed."""
import math
import struct
import subprocess

KEY = b"radiovis-test-key-32-bytes-long!"
KEY_HEX = KEY.hex()
NAN = float("nan")


def f32(x):
    """`x` rounded to float32, as a MAVLink float field carries it."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def same_value(got, want) -> bool:
    """`got` (a decoded field) equals `want`: floats at float32 precision, NaN only to a NaN
    float, lists and tuples element by element."""
    if isinstance(want, (list, tuple)):
        return len(got) == len(want) and all(same_value(g, w) for g, w in zip(got, want))
    if isinstance(want, float):
        if math.isnan(want):
            return isinstance(got, float) and math.isnan(got)
        return f32(float(got)) == f32(want)
    return got == want


def check_fields(msg, want: dict):
    """Assert that every field named in `want` of the pymavlink message `msg` is `same_value`."""
    for k, w in want.items():
        g = getattr(msg, k)
        assert same_value(g, w), f"{msg.get_type()}.{k}: got {g!r}, want {w!r}"


def receiver(rv, key=None):
    """A pymavlink parser of the module `rv` as a ground station (255/0), robust to garbage;
    with `key`, it verifies signatures and rejects unsigned and badly signed frames."""
    mav = rv.MAVLink(None, srcSystem=255, srcComponent=0)
    mav.robust_parsing = True
    if key is not None:
        mav.signing.secret_key = key
    return mav


def run_xcheck(xcheck, *args) -> str:
    """The standard output of `wire_xcheck ARGS...`, which must succeed within 20 s."""
    r = subprocess.run([str(xcheck), *map(str, args)], capture_output=True, text=True, timeout=20)
    assert r.returncode == 0, f"wire_xcheck {' '.join(map(str, args))} failed:\n{r.stderr}"
    return r.stdout


def parse_lines(text):
    """wire_xcheck output -> [{'kind': 'frame'|'dropped', key: value, ...}]."""
    items = []
    for line in text.splitlines():
        kind, *pairs = line.split(" ")
        item = {"kind": kind}
        for p in pairs:
            k, _, v = p.partition("=")
            item[k] = v
        items.append(item)
    return items
