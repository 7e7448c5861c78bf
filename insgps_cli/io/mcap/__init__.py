"""MCAP -> :class:`insgps_cli.log.Log`: our own files and other people's (ROS 2, Foxglove).

Supported channels (chosen by schema name, see :data:`ROLE_OF`):

==========  ================================================  ================  ======================
role        schema                                            encoding          conversion
==========  ================================================  ================  ======================
imu         ``sensor_msgs/msg/Imu``                           cdr               body FLU -> FRD
                                                                                (REP-145; ``imu_frame
                                                                                ="frd"``: no flip)
gps         ``sensor_msgs/msg/NavSatFix``                     cdr               deg -> rad, covariance
                                                                                ENU -> NED by its type
gps         ``foxglove.LocationFix``                          json, protobuf    same (+ velocity ENU)
gps         ``foxglove_msgs/msg/LocationFix``                 cdr               same
vel         ``geometry_msgs/msg/TwistWithCovarianceStamped``  cdr               ENU -> NED, attached to
            ``geometry_msgs/msg/TwistStamped``                                  the nearest fix
mag         ``sensor_msgs/msg/MagneticField``                 cdr               FLU -> FRD
truth       ``insgps_msgs/msg/Truth`` (ours)                   cdr               deg -> rad (NED/FRD)
truth       ``insgps.Truth`` (ours, before 2026-12)           json              deg -> rad (NED/FRD)
truth       ``nav_msgs/msg/Odometry``                         cdr               ECEF or local ENU ->
                                                                                geodetic, FLU/ENU ->
                                                                                q_b^n FRD/NED
==========  ================================================  ================  ======================

Container: the file is walked record by record (``mmap``; no summary needed), so files from any
writer read the same way: chunked or not, zstd / lz4 / uncompressed chunks, with or without
message indexes, chunk indexes, statistics or summary, summaries without schema or channel
records. The summary, when present and intact, supplies the message counts and lets chunks that
hold no wanted channel be skipped without decompressing them. Every chunk used is CRC-checked
(and the data section CRC when nothing was skipped). A chunk that fails its CRC or does not
decompress is skipped when an intact record follows it, and reading goes on; otherwise, and for
a truncated file, reading stops after the last complete, intact chunk (unchunked: message). One
warning line says what was lost.

Decoding: fixed-layout CDR is decoded with numpy over the chunk bytes, grouped by payload length
and string lengths (frame ids may differ between messages), little- or big-endian, trailing
padding allowed; whatever does not fit goes through ``mcap_ros2`` message by message. The first
message of every CDR channel is cross-checked against ``mcap_ros2`` when its schema is a
``ros2msg`` text.

Time: header.stamp (``time="log"``: the MCAP log time); a zero stamp falls back to the log time.
Messages are sorted; exact duplicates (same time, same bytes) are dropped, and of messages with
the same time but different content the first is kept; both are counted in the warnings.

Modules, by concern (each imports only those above it; none imports the writer,
:mod:`insgps_cli.io.mcap_log`, which imports records, numjson and frames from here):

==============  ==================================================================================
records         opcodes, message-record layout, Schema/Channel records, record-body reader,
                message-index and chunk-header parsers, the damaged-file exceptions
roles           schema names and the role (imu, gps, vel, mag, truth) each plays
frames          NED <-> ENU of vectors and covariances
numjson         fixed-width JSON numbers; vectorised decode of same-layout JSON payloads
inflate         chunk decompression with size and CRC checks
container       footer/summary section; the linear scan handing message blocks to a sink
decoder         per-channel decoder base, duplicate-row hashes, column concatenation
cdr             vectorised CDR of fixed-layout ROS 2 messages (mcap_ros2 as reference/fallback)
foxglove        foxglove.LocationFix in JSON and protobuf
channels        decoder per channel (make_decoder, our JSON truth) and the scan's sinks
assemble        channel selection, time order, duplicates, warnings, conversion to a Log
==============  ==================================================================================
"""

from __future__ import annotations

from .assemble import canonical_name, classify, order, read_mcap, select
from .cdr import CDR_OUT, CDR_PREFIX, CDR_SPECS, cdr_decode_rows, cdr_fields
from .channels import make_decoder
from .roles import (CDR_SCHEMAS, JSON_SCHEMAS, ROLE_FLAG, ROLE_NAME, ROLE_OF, ROLES, S_FIX, S_IMU, S_LOCFIX,
                    S_LOCFIX_ROS, S_MAG, S_ODOM, S_TRUTH, S_TRUTH_CDR, S_TW, S_TWC)

__all__ = ["CDR_OUT", "CDR_PREFIX", "CDR_SCHEMAS", "CDR_SPECS", "JSON_SCHEMAS", "ROLES", "ROLE_FLAG", "ROLE_NAME",
           "ROLE_OF", "S_FIX", "S_IMU", "S_LOCFIX", "S_LOCFIX_ROS", "S_MAG", "S_ODOM", "S_TRUTH", "S_TRUTH_CDR",
           "S_TW", "S_TWC", "canonical_name", "cdr_decode_rows", "cdr_fields", "classify", "make_decoder", "order",
           "read_mcap", "select"]
