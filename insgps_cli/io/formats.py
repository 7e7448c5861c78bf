"""Machine-readable format specs, loaded at run time from ``<repo>/formats``.

The specs live at the repository root (``formats/``) next to the ``insgps_cli`` package; with the
editable install (``pip install -e .``) ``Path(__file__).resolve().parents[2] / "formats"`` is that
folder. ``INSGPS_FORMATS_DIR`` overrides the location (e.g. for a non-editable install).
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

#: ROS 2 schema name -> path of its concatenated msgdef (rosbag2 layout) below ``formats/ros2``.
ROS2_MSGDEFS = {
    "sensor_msgs/msg/Imu": "sensor_msgs/msg/Imu.msg",
    "sensor_msgs/msg/NavSatFix": "sensor_msgs/msg/NavSatFix.msg",
    "sensor_msgs/msg/MagneticField": "sensor_msgs/msg/MagneticField.msg",
    "geometry_msgs/msg/TwistWithCovarianceStamped": "geometry_msgs/msg/TwistWithCovarianceStamped.msg",
    "geometry_msgs/msg/TwistStamped": "geometry_msgs/msg/TwistStamped.msg",
    "nav_msgs/msg/Odometry": "nav_msgs/msg/Odometry.msg",
    "insgps_msgs/msg/Truth": "insgps_msgs/msg/Truth.msg",
}


def formats_dir() -> Path:
    """The folder holding the format specs (``<repo>/formats``)."""
    env = os.environ.get("INSGPS_FORMATS_DIR")
    d = Path(env) if env else Path(__file__).resolve().parents[2] / "formats"
    if not d.is_dir():
        raise FileNotFoundError(f"insgps format specs not found at {d} (set INSGPS_FORMATS_DIR)")
    return d


@lru_cache(maxsize=None)
def ros2_msgdef(schema_name: str) -> str:
    """Complete concatenated ROS 2 msgdef text for ``schema_name`` (e.g. ``"sensor_msgs/msg/Imu"``)."""
    return (formats_dir() / "ros2" / ROS2_MSGDEFS[schema_name]).read_text(encoding="utf-8")


@lru_cache(maxsize=None)
def json_schema_text(name: str) -> str:
    """Raw text of ``formats/jsonschema/<name>.json`` (written verbatim into MCAP schema records)."""
    return (formats_dir() / "jsonschema" / f"{name}.json").read_text(encoding="utf-8")


def json_schema(name: str) -> dict:
    """Parsed JSON Schema ``formats/jsonschema/<name>.json`` (a fresh dict each call)."""
    return json.loads(json_schema_text(name))


@lru_cache(maxsize=None)
def _csv_spec(kind: str) -> tuple:
    spec = json.loads((formats_dir() / "csv" / f"{kind}.json").read_text(encoding="utf-8"))
    return tuple((c["name"], c["unit"], c["description"], bool(c["required"])) for c in spec["columns"])


def csv_columns(kind: str) -> list[dict]:
    """Column spec of ``<kind>.csv`` (kind in imu, gps, mag, truth): list of
    ``{name, unit, description, required}`` in file order."""
    return [dict(name=n, unit=u, description=d, required=r) for n, u, d, r in _csv_spec(kind)]


def json_default(o):
    """``json.dumps(default=...)`` for the metadata we write: numpy arrays and scalars, tuples, paths."""
    import numpy as np
    from pathlib import Path as _P

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    if isinstance(o, _P):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")
