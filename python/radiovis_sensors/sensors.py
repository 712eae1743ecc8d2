"""The two sensor components the service listens to: the radio receiver (RADIOVIS_RSSI) and
the camera detector (RADIOVIS_DETECTION). Values are checked against what the service accepts
(src/mavlink/decode.rs): a value it would drop raises ValueError here instead."""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

from .clock import MonotonicClock
from .link import MAV_TYPE_CAMERA, MAV_TYPE_GENERIC, as_link

# The service's defaults (config/default.toml [sensors]).
SYSTEM_ID = 1
RADIO_COMPONENT_ID = 25  # MAV_COMP_ID_USER1
CAMERA_COMPONENT_ID = 100  # MAV_COMP_ID_CAMERA
# The RSSI (and noise floor) range the service accepts, dBm (src/mavlink/decode.rs).
RSSI_RANGE_DBM = (-150.0, 0.0)

_U64 = 2 ** 64
_U32 = 2 ** 32
_NAN = float("nan")


def _time(clock: MonotonicClock, time_usec: Optional[int]) -> int:
    if time_usec is None:
        return clock.now_usec()
    t = int(time_usec)
    if t != time_usec or not 0 <= t < _U64:
        raise ValueError(f"time_usec {time_usec!r}: must be an integer in 0..2^64-1")
    return t


def _finite(name: str, x, lo: float, hi: float) -> float:
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} = {x}: must be finite")
    if not lo <= x <= hi:
        raise ValueError(f"{name} = {x}: must be within [{lo}, {hi}] (the service drops "
                         "it as out_of_range)")
    return x


def _uint(name: str, x, bits: int) -> int:
    v = int(x)
    if v != x or not 0 <= v < 2 ** bits:
        raise ValueError(f"{name} {x!r}: must be an integer in 0..{2 ** bits - 1}")
    return v


class Radio:
    """The radio receiver component: RADIOVIS_RSSI from (link system, `component_id`), one
    per measurement, for `beacon_id` on receiver/antenna `receiver_id`."""

    MAV_TYPE = MAV_TYPE_GENERIC

    def __init__(self, link, component_id: int = RADIO_COMPONENT_ID, receiver_id: int = 0,
                 beacon_id: int = 1, clock: Optional[MonotonicClock] = None):
        self.link = as_link(link)
        self.component_id = _uint("component_id", component_id, 8)
        self.receiver_id = _uint("receiver_id", receiver_id, 8)
        self.beacon_id = _uint("beacon_id", beacon_id, 32)
        self.clock = clock or self.link.clock
        self.link.register(self.component_id, self.MAV_TYPE)
        self.sent = 0

    def message(self, rssi_dbm: float, time_usec: Optional[int] = None,
                noise_dbm: Optional[float] = None):
        """The RADIOVIS_RSSI message (not sent). `time_usec` None: now on `clock`;
        `noise_dbm` None: unknown (NaN on the wire)."""
        rssi = _finite("rssi_dbm", rssi_dbm, *RSSI_RANGE_DBM)
        noise = _NAN if noise_dbm is None or math.isnan(float(noise_dbm)) \
            else _finite("noise_dbm", noise_dbm, *RSSI_RANGE_DBM)
        return self.link.mav.radiovis_rssi_encode(_time(self.clock, time_usec), rssi, noise,
                                                  self.beacon_id, self.receiver_id)

    def send(self, rssi_dbm: float, time_usec: Optional[int] = None,
             noise_dbm: Optional[float] = None):
        """Send one RSSI sample; returns the message sent. Stamp the sample when it was
        measured: `time_usec=radio.clock.now_usec()` taken then, or None for now."""
        msg = self.message(rssi_dbm, time_usec, noise_dbm)
        self.link.send(msg, self.component_id)
        self.sent += 1
        return msg

    def heartbeat(self):
        """One HEARTBEAT of this component (MAV_TYPE_GENERIC, as the in-repo SITL's radio)."""
        return self.link.heartbeat(self.component_id, self.MAV_TYPE)


class Camera:
    """The camera detector component: one RADIOVIS_DETECTION per processed frame, hit or miss
    (a frame without the target is information for the filter), from (link system,
    `component_id`)."""

    MAV_TYPE = MAV_TYPE_CAMERA

    def __init__(self, link, component_id: int = CAMERA_COMPONENT_ID,
                 clock: Optional[MonotonicClock] = None, first_frame_seq: int = 0):
        self.link = as_link(link)
        self.component_id = _uint("component_id", component_id, 8)
        self.clock = clock or self.link.clock
        self.next_frame_seq = _uint("first_frame_seq", first_frame_seq, 32)
        self.link.register(self.component_id, self.MAV_TYPE)
        self.sent = 0

    def message(self, detected: bool, u: Optional[float] = None, v: Optional[float] = None,
                confidence: float = 0.0, frame_seq: Optional[int] = None,
                time_usec: Optional[int] = None, class_id: int = 0):
        """The RADIOVIS_DETECTION message (not sent); does not advance the frame counter."""
        seq = self.next_frame_seq if frame_seq is None else _uint("frame_seq", frame_seq, 32)
        if detected:
            if u is None or v is None:
                raise ValueError("a detection needs its image position u, v")
            u = _finite("u", u, 0.0, 1.0)
            v = _finite("v", v, 0.0, 1.0)
        else:
            for name, x in (("u", u), ("v", v)):
                if x is not None and not math.isnan(float(x)):
                    raise ValueError(f"a miss has no image position: {name} = {x!r} "
                                     "(pass None)")
            u = v = _NAN
        conf = _finite("confidence", confidence, 0.0, 1.0)
        return self.link.mav.radiovis_detection_encode(
            _time(self.clock, time_usec), seq, 1 if detected else 0, u, v, conf,
            _uint("class_id", class_id, 16))

    def send(self, detected: bool, u: Optional[float] = None, v: Optional[float] = None,
             confidence: float = 0.0, frame_seq: Optional[int] = None,
             time_usec: Optional[int] = None, class_id: int = 0):
        """Send the result of one frame; returns the message sent.

        - `detected`: the target is in this frame; then `u`, `v` are its normalised image
          position, 0..1 (u: 0 left edge, 1 right edge; v: 0 top edge, 1 bottom edge), and
          `confidence` 0..1. A miss: `u`, `v` None (sent as NaN), confidence 0 by default.
        - `frame_seq`: None for the next one (the previous + 1, from `first_frame_seq`);
          the service drops a repeated frame_seq as a duplicate.
        - `time_usec`: the frame's exposure time on `clock` (take `camera.clock.now_usec()`
          when the frame is captured: the service projects the detection with the vehicle's
          pose at that time); None stamps it now.
        """
        msg = self.message(detected, u, v, confidence, frame_seq, time_usec, class_id)
        self.link.send(msg, self.component_id)
        self.next_frame_seq = (msg.frame_seq + 1) % _U32
        self.sent += 1
        return msg

    def send_box(self, box: Optional[Sequence[float]], width_px: float, height_px: float,
                 confidence: float = 1.0, frame_seq: Optional[int] = None,
                 time_usec: Optional[int] = None, class_id: int = 0):
        """A detection at the centre of `box` = (x0, y0, x1, y1) in pixels of a
        `width_px` x `height_px` image, or a miss when `box` is None."""
        if box is None:
            return self.send(False, frame_seq=frame_seq, time_usec=time_usec,
                             class_id=class_id)
        u, v = box_centre_uv(box, width_px, height_px)
        return self.send(True, u, v, confidence, frame_seq, time_usec, class_id)

    def heartbeat(self):
        """One HEARTBEAT of this component (MAV_TYPE_CAMERA, as the in-repo SITL's camera)."""
        return self.link.heartbeat(self.component_id, self.MAV_TYPE)


def box_centre_uv(box: Sequence[float], width_px: float, height_px: float
                  ) -> Tuple[float, float]:
    """The normalised image position (u, v) of the centre of a bounding box
    (x0, y0, x1, y1) in pixel coordinates (origin at the top-left corner of the image, x to
    the right, y down, the image spanning 0..width_px x 0..height_px): u = centre x / width,
    v = centre y / height, clamped to [0, 1] (a box partly outside the image)."""
    if not (width_px > 0 and height_px > 0):
        raise ValueError(f"image size {width_px} x {height_px}: must be positive")
    x0, y0, x1, y1 = (float(c) for c in box)
    if not all(math.isfinite(c) for c in (x0, y0, x1, y1)):
        raise ValueError(f"box {tuple(box)}: coordinates must be finite")
    u = 0.5 * (x0 + x1) / width_px
    v = 0.5 * (y0 + y1) / height_px
    return min(1.0, max(0.0, u)), min(1.0, max(0.0, v))
