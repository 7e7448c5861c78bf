"""Time scales (insgps_cli/timebase.py): GPS week/sow, RTKLIB's GPST count, UTC with leap seconds."""

from __future__ import annotations

import datetime as dt

import pytest

from insgps_cli import timebase as tb

NS = tb.NS


def test_gps_epoch_and_week():
    assert tb.gps_ns_from_calendar(1980, 1, 6, 0, 0, 0.0) == 0
    # GPS week 2374 starts on Sunday 2025-07-06 (the rtklibexplorer drive is in it)
    assert tb.gps_ns_from_calendar(2025, 7, 6, 0, 0, 0.0) == 2374 * tb.WEEK_S * NS
    g = tb.gps_ns_from_calendar(2025, 7, 8, 19, 34, 21.854)
    w, sow = tb.week_sow_from_gps_ns(g)
    assert w == 2374 and sow == pytest.approx(2 * 86400 + 19 * 3600 + 34 * 60 + 21.854, abs=1e-9)
    assert tb.gps_ns_from_week_sow(w, sow) == g


def test_rtklib_gpst_count():
    unix_like = int(dt.datetime(2025, 7, 8, 19, 34, 21, tzinfo=dt.timezone.utc).timestamp()) * NS
    assert tb.gps_from_rtklib_ns(unix_like) == tb.gps_ns_from_calendar(2025, 7, 8, 19, 34, 21.0)


@pytest.mark.parametrize("when,leap", [((1980, 1, 6), 0), ((1990, 1, 1), 6), ((2016, 12, 31), 17),
                                       ((2017, 1, 1), 18), ((2026, 12, 13), 18)])
def test_leap_seconds(when, leap):
    u = int(dt.datetime(*when, 12, 0, tzinfo=dt.timezone.utc).timestamp()) * NS
    assert tb.unix_to_gps_ns(u) - (u - tb.GPS_EPOCH_UNIX_S * NS) == leap * NS
    assert tb.gps_to_unix_ns(tb.unix_to_gps_ns(u)) == u


def test_round_trip_across_the_2017_leap_second():
    u0 = int(dt.datetime(2016, 12, 31, 23, 59, 0, tzinfo=dt.timezone.utc).timestamp()) * NS
    for k in range(0, 130 * NS, NS // 2):
        assert tb.gps_to_unix_ns(tb.unix_to_gps_ns(u0 + k)) == u0 + k


def test_convert_t0_and_common_base():
    g = tb.gps_ns_from_week_sow(2303, 403575.848)
    assert tb.convert_t0(g, "gps", "gps_sow") == int(round(403575.848 * NS))
    u = tb.convert_t0(g, "gps", "unix")
    assert tb.convert_t0(u, "unix", "gps") == g
    with pytest.raises(ValueError):
        tb.convert_t0(5, "gps_sow", "gps")
    with pytest.raises(ValueError):
        tb.convert_t0(5, "relative", "unix")
    assert tb.common_base("unix", "gps") == "gps"
    assert tb.common_base("gps", "gps_sow") == "gps_sow"
    assert tb.common_base("relative", "gps") is None
