"""Machine-readable format specs, loaded at run time as package data of ``insgps_cli.formats``.

The specs live in the repository's top-level ``formats/`` folder, where the README and the docs point;
``pyproject.toml`` maps that folder to the subpackage ``insgps_cli.formats`` (``package-dir``), so a
wheel, ``pip install .`` and the editable install all carry it and :func:`formats_dir` finds it through
:mod:`importlib.resources`. ``INSGPS_FORMATS_DIR`` overrides the location.

One case has no ``insgps_cli.formats``: a source checkout imported directly (``python -m pytest`` or
``python -m insgps_cli.cli`` inside a checkout that is not installed editable puts the checkout's
``insgps_cli`` first, and its subpackages are searched only there); then the checkout's own
``formats/`` is used. tests/test_package.py builds the wheel and checks that it ships every file
loaded here.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

PACKAGE = "insgps_cli.formats"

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


#: JSON Schemas below ``formats/jsonschema`` written into MCAP schema records / used by the readers
JSON_SCHEMAS = ("foxglove.LocationFix", "insgps.CsvMeta", "insgps.Truth")

#: column specs below ``formats/csv`` (``export`` is the solution export, :mod:`insgps_cli.export`)
CSV_SPECS = ("imu", "gps", "mag", "truth", "odometer", "export")


def resource_files() -> list[str]:
    """Every file below ``formats/`` that the code loads at run time (relative POSIX paths)."""
    return ([f"ros2/{v}" for v in ROS2_MSGDEFS.values()] + [f"jsonschema/{n}.json" for n in JSON_SCHEMAS]
            + [f"csv/{k}.json" for k in CSV_SPECS])


@lru_cache(maxsize=1)
def _package_root() -> Traversable | None:
    try:
        return resources.files(PACKAGE)
    except ModuleNotFoundError:
        return None


def formats_dir() -> Traversable:
    """The folder holding the format specs: the package data ``insgps_cli.formats`` (a
    :class:`~importlib.abc.Traversable`: ``/``, ``read_text``, ``read_bytes``, ``is_file``)."""
    env = os.environ.get("INSGPS_FORMATS_DIR")
    if env:
        d = Path(env)
        if not d.is_dir():
            raise FileNotFoundError(f"INSGPS_FORMATS_DIR={env}: no such folder")
        return d
    root = _package_root()
    if root is not None:
        return root
    checkout = Path(__file__).resolve().parents[2] / "formats"     # a source checkout, not installed
    if (checkout / "__init__.py").is_file():
        return checkout
    raise FileNotFoundError(f"insgps format specs not found: no package {PACKAGE} (a broken install? "
                            "reinstall insgps) and no source checkout's formats/ beside the package")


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
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")
