"""RTKLIB .pos fields converted POS_BLOCK lines at a time (io/rtklib_pos.py: bounded memory of the
parse, the fixes themselves kept whole): the same fixes bit for bit at any block size, dms included,
and a bad field in a later block reported at its own line, as the whole-column conversion did."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_io_text import LLH_HEADER, write_pos

from insgps_cli.errors import LogError
from insgps_cli.io import rtklib_pos


def _times(n):
    return [f"2373 {243258.25 + 0.25 * k:.3f}" for k in range(n)]


def _parse(p, block, monkeypatch):
    monkeypatch.setattr(rtklib_pos, "POS_BLOCK", block)
    return rtklib_pos.parse_pos(p)


@pytest.mark.parametrize("dms", [False, True])
def test_pos_blocks_give_the_same_fixes(tmp_path, monkeypatch, dms):
    hdr = LLH_HEADER.replace("latitude(deg) longitude(deg)", "latitude(d'\") longitude(d'\")") if dms else LLH_HEADER
    pf = "  40 06 00.12345  -105 12 00.54321  1600.0000" if dms else None
    p = write_pos(tmp_path / "a.pos", _times(1000), q=[1 + (k % 7 == 0) for k in range(1000)], header=hdr,
                  pos_fields=pf)
    ref = _parse(p, 1 << 20, monkeypatch)
    for block in (1, 3, 64, 999):
        got = _parse(p, block, monkeypatch)
        assert (got.t0_ns, got.time_base, got.warnings, got.conversions) == \
            (ref.t0_ns, ref.time_base, ref.warnings, ref.conversions)
        for f in dataclasses.fields(ref.gps):
            a, b = getattr(got.gps, f.name), getattr(ref.gps, f.name)
            assert (a is None and b is None) or np.asarray(a).tobytes() == np.asarray(b).tobytes(), f.name


@pytest.mark.parametrize("field,what", [(4, "h"), (5, "Q")])
def test_pos_bad_field_in_a_later_block(tmp_path, monkeypatch, field, what):
    p = write_pos(tmp_path / "b.pos", _times(300))
    lines = p.read_text().split("\n")
    f = lines[250].split()
    f[field] = "1.2.3" if what == "h" else "x"
    lines[250] = " ".join(f)
    p.write_text("\n".join(lines))
    msgs = []
    for block in (16, 1 << 20):
        with pytest.raises(LogError) as e:
            _parse(p, block, monkeypatch)
        msgs.append(str(e.value))
    assert msgs[0] == msgs[1] and "line 251" in msgs[0] and f"column {what}" in msgs[0], msgs
