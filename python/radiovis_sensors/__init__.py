"""Feed real sensors to the radiovis service over MAVLink.

    import radiovis_sensors as rs

    link = rs.connect("udpout:127.0.0.1:14560", source_system=1, heartbeats=True)
    radio = rs.Radio(link, component_id=25, receiver_id=0, beacon_id=1)
    camera = rs.Camera(link, component_id=100)
    radio.send(-71.5)                        # dBm, stamped now on link.clock
    camera.send(True, u=0.52, v=0.47, confidence=0.9)
    camera.send(False)                       # a frame without the target

The radiovis dialect is generated from src/mavlink/radiovis.xml with pymavlink's mavgen on
first use and cached per user (see `radiovis_sensors._dialect`).
"""
from ._dialect import DialectError, cache_root, dialect, dialect_path, xml_path
from .cli import add_link_arguments, connect_from_args, link_summary
from .clock import MonotonicClock
from .link import (
    MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE, MAV_TYPE_CAMERA, MAV_TYPE_GENERIC, Heartbeat,
    Link, connect, load_key,
)
from .sensors import (
    CAMERA_COMPONENT_ID, RADIO_COMPONENT_ID, RSSI_RANGE_DBM, SYSTEM_ID, Camera, Radio,
    box_centre_uv,
)

__version__ = "0.1.0"

__all__ = [
    "CAMERA_COMPONENT_ID", "Camera", "DialectError", "Heartbeat", "Link",
    "MAV_AUTOPILOT_INVALID", "MAV_STATE_ACTIVE", "MAV_TYPE_CAMERA", "MAV_TYPE_GENERIC",
    "MonotonicClock", "RADIO_COMPONENT_ID", "RSSI_RANGE_DBM", "Radio", "SYSTEM_ID",
    "add_link_arguments", "box_centre_uv", "cache_root", "connect", "connect_from_args",
    "dialect", "dialect_path", "link_summary", "load_key", "xml_path", "__version__",
]
