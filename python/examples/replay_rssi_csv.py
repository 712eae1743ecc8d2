#!/usr/bin/env python3
"""Replay a CSV of RSSI samples to the radiovis service as RADIOVIS_RSSI, paced by the
samples' own times (real time, or --speed times faster; --speed 0: as fast as possible).

The CSV is the one `radiovis-sim calibrate` reads (docs/field.md, "The CSV route"): a header
line, comma-separated, no quoting, `#` lines and blank lines skipped. Columns, in any order:
  rssi_dbm                required
  time_s or time_usec     required: when the sample was measured (seconds / microseconds)
  noise_dbm               optional (absent, empty or NaN: unknown)
  beacon_id, receiver_id  optional, per sample (else --beacon-id / --receiver-id)
Other columns (rx_n, range_m, ...) are ignored.

  python/examples/replay_rssi_csv.py sim/tests/data/calibration-walk.csv \\
      --connect udpout:127.0.0.1:14560 --speed 10

Stamps (--stamps): `send` (default) stamps each sample with the sender's monotonic clock when
it is sent, which is what the service expects of a live receiver: it fuses each sample with
the vehicle's position at its stamp. `csv` sends the CSV's own times (time_usec as is,
time_s x 1e6): for a replay whose times are already on the receiver's clock. Either way the
stamps of one receiver must increase: the service drops a repeated stamp as a duplicate.
"""
import argparse
import math
import sys
import time
from pathlib import Path

try:
    import radiovis_sensors as rs
except ImportError:  # run from the repository without installing the package
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import radiovis_sensors as rs


class CsvError(ValueError):
    pass


def read_samples(path):
    """[(line, time_s, time_usec or None, rssi_dbm, noise_dbm or None, beacon or None,
    receiver or None)] from the CSV at `path`."""
    rows = []
    header = None
    with open(path, newline="") as f:
        for lineno, line in enumerate(f, 1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = [x.strip() for x in text.split(",")]
            if header is None:
                header = {name: i for i, name in enumerate(fields)}
                if "rssi_dbm" not in header:
                    raise CsvError(f"{path}: line {lineno}: no rssi_dbm column")
                if "time_s" not in header and "time_usec" not in header:
                    raise CsvError(f"{path}: line {lineno}: no time_s or time_usec column")
                continue
            if len(fields) != len(header):
                raise CsvError(f"{path}: line {lineno}: {len(fields)} fields, the header "
                               f"has {len(header)}")

            def get(name, kind=float, required=False):
                if name not in header:
                    return None
                raw = fields[header[name]]
                if raw == "" and not required:
                    return None
                try:
                    return kind(raw)
                except ValueError:
                    raise CsvError(f"{path}: line {lineno}: column {name}: `{raw}` is not "
                                   f"{'an integer' if kind is int else 'a number'}") from None

            time_usec = get("time_usec", int, required=True)
            time_s = time_usec * 1e-6 if time_usec is not None else get("time_s",
                                                                         required=True)
            if not math.isfinite(time_s):
                raise CsvError(f"{path}: line {lineno}: the time is not finite")
            noise = get("noise_dbm")
            rows.append((lineno, time_s, time_usec, get("rssi_dbm", required=True),
                         None if noise is None or math.isnan(noise) else noise,
                         get("beacon_id", int), get("receiver_id", int)))
    if header is None:
        raise CsvError(f"{path}: no header line")
    for (_, a, *_), (lineno, b, *_) in zip(rows, rows[1:]):
        if b < a:
            raise CsvError(f"{path}: line {lineno}: the time goes back ({b} < {a})")
    return rows


def replay(samples, radio, args):
    """Send the samples, paced by --speed, until the last or Ctrl-C; `radio(beacon, receiver)`
    is the Radio for a sample's ids (None: the defaults). Returns (sent, skipped, seconds)."""
    t_first = samples[0][1]
    start = time.monotonic()
    sent = skipped = 0
    try:
        for lineno, t_s, t_us, rssi, noise, beacon, receiver in samples:
            if args.speed > 0:
                delay = start + (t_s - t_first) / args.speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            stamp = None
            if args.stamps == "csv":
                stamp = t_us if t_us is not None else int(round(t_s * 1e6))
            try:
                msg = radio(beacon, receiver).send(rssi, time_usec=stamp, noise_dbm=noise)
            except ValueError as e:
                # A value the service would drop (not finite, outside [-150, 0] dBm).
                skipped += 1
                print(f"replay_rssi_csv: line {lineno}: skipped: {e}", file=sys.stderr)
                continue
            sent += 1
            if args.verbose:
                print(f"line {lineno}: time_usec={msg.time_usec} rssi_dbm={msg.rssi_dbm:.2f} "
                      f"beacon_id={msg.beacon_id} receiver_id={msg.receiver_id}")
    except KeyboardInterrupt:
        pass
    return sent, skipped, time.monotonic() - start


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("csv", help="the samples")
    rs.add_link_arguments(p, rs.RADIO_COMPONENT_ID, "radio")
    p.add_argument("--speed", type=float, default=1.0,
                   help="replay this many times faster than the CSV's times (0: no pacing)")
    p.add_argument("--stamps", choices=("send", "csv"), default="send")
    p.add_argument("--beacon-id", type=int, default=1)
    p.add_argument("--receiver-id", type=int, default=0)
    p.add_argument("-v", "--verbose", action="store_true", help="print every sample sent")
    args = p.parse_args(argv)
    if args.speed < 0:
        p.error("--speed must be >= 0")
    try:
        samples = read_samples(args.csv)
    except (OSError, CsvError) as e:
        print(f"replay_rssi_csv: {e}", file=sys.stderr)
        return 2
    if not samples:
        print(f"replay_rssi_csv: {args.csv}: no samples", file=sys.stderr)
        return 2

    with rs.connect_from_args(args) as link:
        radios = {}

        def radio(beacon, receiver):
            key = (args.beacon_id if beacon is None else beacon,
                   args.receiver_id if receiver is None else receiver)
            if key not in radios:
                radios[key] = rs.Radio(link, args.component, receiver_id=key[1],
                                       beacon_id=key[0])
            return radios[key]

        radio(None, None)  # registered for the heartbeat before the first sample
        if not args.no_heartbeat:
            link.start_heartbeats()
        sent, skipped, elapsed = replay(samples, radio, args)
    print(f"replay_rssi_csv: sent {sent} samples ({skipped} skipped) in {elapsed:.2f} s "
          f"to {rs.link_summary(args)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
