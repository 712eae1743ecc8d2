#!/usr/bin/env python3
"""A camera loop for the radiovis service: per frame, call a detector, send
RADIOVIS_DETECTION at the centre of its best bounding box, or a miss.

The detector is any function `detect() -> (boxes, (width_px, height_px))` or
`-> (boxes, (width_px, height_px), t_capture)`:
  boxes      a list of (x0, y0, x1, y1) or (x0, y0, x1, y1, score) in pixels (origin at the
             image's top-left corner, x right, y down); empty when the target is not seen
  t_capture  optional: time.monotonic() when the frame was captured (default: just before
             the call), the exposure time the service projects the detection with
The best box is the highest-scoring one at or above --min-score (boxes without a score: the
largest). Give your own with --detector MODULE:FUNCTION (MODULE importable, e.g. a file
my_detector.py in the current directory); the default, `dummy`, is a synthetic target that
circles the image and is missed every fourth frame.

  python/examples/camera_loop.py --connect udpout:127.0.0.1:14560 --rate 2
  python/examples/camera_loop.py --detector my_detector:detect --frames 100

Send one detection per processed frame, hits and misses alike: the service fuses a miss as
information (the target is not where the camera looks), and it sets its camera failsafe after
[sensors] camera_timeout_s without frames.
"""
import argparse
import importlib
import math
import os
import sys
import time
from pathlib import Path

try:
    import radiovis_sensors as rs
except ImportError:  # run from the repository without installing the package
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    import radiovis_sensors as rs


class DummyDetector:
    """A 40 x 40 px target circling the centre of a 640 x 480 image, one turn per 40 frames,
    missed every fourth frame."""

    width_px, height_px = 640, 480

    def __init__(self):
        self.frame = 0

    def __call__(self):
        i = self.frame
        self.frame += 1
        if i % 4 == 3:
            return [], (self.width_px, self.height_px)
        a = 2 * math.pi * i / 40
        cx = self.width_px / 2 + 150 * math.cos(a)
        cy = self.height_px / 2 + 100 * math.sin(a)
        boxes = [(cx - 20, cy - 20, cx + 20, cy + 20, 0.9),
                 (10, 10, 30, 30, 0.2)]  # a weak distractor, below --min-score
        return boxes, (self.width_px, self.height_px)


def best_box(boxes, min_score=0.0):
    """The box to report: (x0, y0, x1, y1, score or None), or None."""
    best = None
    for b in boxes:
        x0, y0, x1, y1 = (float(c) for c in b[:4])
        score = float(b[4]) if len(b) > 4 else None
        if score is not None and score < min_score:
            continue
        rank = score if score is not None else (x1 - x0) * (y1 - y0)
        if best is None or rank > best[0]:
            best = (rank, (x0, y0, x1, y1, score))
    return None if best is None else best[1]


def load_detector(spec):
    if spec == "dummy":
        return DummyDetector()
    module_name, _, func = spec.partition(":")
    if not func:
        raise ValueError(f"--detector {spec}: expected MODULE:FUNCTION")
    sys.path.insert(0, os.getcwd())
    return getattr(importlib.import_module(module_name), func)


def process_frame(camera, detect, min_score=0.0, class_id=0):
    """One frame: detect, send; returns the message sent."""
    t_call = time.monotonic()
    result = detect()
    boxes, (width, height) = result[0], result[1]
    t_capture = result[2] if len(result) > 2 else t_call
    stamp = camera.clock.from_monotonic(t_capture)
    box = best_box(boxes, min_score)
    if box is None:
        return camera.send(False, time_usec=stamp, class_id=class_id)
    confidence = 1.0 if box[4] is None else min(1.0, max(0.0, box[4]))
    return camera.send_box(box[:4], width, height, confidence=confidence, time_usec=stamp,
                           class_id=class_id)


def run(camera, detect, args):
    """Process frames at --rate until --frames are done or Ctrl-C; returns (hits, misses)."""
    period = 1.0 / args.rate if args.rate > 0 else 0.0
    next_t = time.monotonic()
    hits = misses = 0
    try:
        while args.frames == 0 or hits + misses < args.frames:
            msg = process_frame(camera, detect, args.min_score, args.class_id)
            if msg.detected:
                hits += 1
            else:
                misses += 1
            if args.verbose:
                where = f"u={msg.u:.4f} v={msg.v:.4f} confidence={msg.confidence:.2f}" \
                    if msg.detected else "miss"
                print(f"frame {msg.frame_seq}: time_usec={msg.time_usec} {where}")
            if period:
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    next_t = time.monotonic()  # the detector is slower than --rate
    except KeyboardInterrupt:
        pass
    return hits, misses


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    rs.add_link_arguments(p, rs.CAMERA_COMPONENT_ID, "camera")
    p.add_argument("--detector", default="dummy", help="MODULE:FUNCTION, or dummy")
    p.add_argument("--rate", type=float, default=2.0,
                   help="frames per second (the service's [sensors] frame_period_s is "
                        "0.5 s by default); 0: as fast as the detector runs")
    p.add_argument("--frames", type=int, default=0, help="stop after this many (0: never)")
    p.add_argument("--min-score", type=float, default=0.5)
    p.add_argument("--class-id", type=int, default=0)
    p.add_argument("-v", "--verbose", action="store_true", help="print every frame sent")
    args = p.parse_args(argv)
    if args.rate < 0 or args.frames < 0:
        p.error("--rate and --frames must be >= 0")
    detect = load_detector(args.detector)

    with rs.connect_from_args(args) as link:
        camera = rs.Camera(link, args.component)
        if not args.no_heartbeat:
            link.start_heartbeats()
        hits, misses = run(camera, detect, args)
    print(f"camera_loop: {hits + misses} frames ({hits} hits, {misses} misses) to "
          f"{rs.link_summary(args)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
