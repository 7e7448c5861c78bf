"""The MCAP reader's names at their former place, for code written before the reader became the
package :mod:`insgps_cli.io.mcap` (split by concern: records, container, inflate, cdr, foxglove,
channels, assemble). New code imports from the package; patch a setting (e.g. ``_PREFETCH``) in
the module that defines it, not here."""

from __future__ import annotations

from .mcap import assemble, cdr, channels, container, decoder, foxglove, inflate, records, roles

for _m in (records, roles, inflate, container, decoder, cdr, foxglove, channels, assemble):
    globals().update({k: v for k, v in vars(_m).items() if not k.startswith("__")})
del _m
