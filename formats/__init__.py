"""The format specifications as package data: this folder is installed as ``insgps_cli.formats``
(``package-dir`` in pyproject.toml) and read through importlib.resources by insgps_cli/io/formats.py."""
