"""Units as data sheets write them: "15 mGal", "0.1 deg/sqrt(h)", "50 ug", "0.003 m/s/sqrt(h)", "1 mrad".

A small table of unit symbols (each an SI factor and a dimension over metre, second, radian and
tesla) and a parser of products, quotients, powers and square roots of them. Used by the tuning
configuration (config.py) to convert a value with its unit, once at load, into the unit of its
key; a unit of another dimension is refused.

Not pint: pint reads ``mg``/``ug`` as milligram/microgram (a data sheet's accelerometer bias in
``mg`` is milli-g), has no ``sqrt()`` in unit expressions (``deg/sqrt(h)``), and its import and
registry took 1.7 s on this machine, paid by every replay. Here symbols are case-sensitive:
``g`` is standard gravity 9.80665 m/s^2 (there is no mass in any key), ``G`` is gauss.

Grammar: ``value [unit]``; unit := term (('/' | '*' | '·' | ' ') term)*, left to right;
term := atom ['^' number] | 'sqrt(' unit ')' ['^' number] | '√' atom | '(' unit ')' ['^' number];
``1/s`` and ``h^-1`` work; ``sqrt(h)``, ``√h``, ``h^0.5`` and ``rtHz`` (= sqrt(Hz)) are the same.
"""

from __future__ import annotations

import math
import re
from fractions import Fraction

#: dimension axes: metre, second, radian, tesla
_AXES = ("m", "s", "rad", "T")
_G0 = 9.80665
_DEG = math.pi / 180.0


def _d(m=0, s=0, rad=0, T=0):
    return (Fraction(m), Fraction(s), Fraction(rad), Fraction(T))


_LEN, _TIME, _ANG, _ACC, _MAG, _ONE = _d(m=1), _d(s=1), _d(rad=1), _d(m=1, s=-2), _d(T=1), _d()

#: symbol -> (SI factor, dimension)
UNITS: dict[str, tuple[float, tuple]] = {
    # length
    "m": (1.0, _LEN), "km": (1e3, _LEN), "cm": (1e-2, _LEN), "mm": (1e-3, _LEN), "um": (1e-6, _LEN),
    "µm": (1e-6, _LEN), "ft": (0.3048, _LEN),
    # time and frequency
    "s": (1.0, _TIME), "sec": (1.0, _TIME), "ms": (1e-3, _TIME), "min": (60.0, _TIME), "h": (3600.0, _TIME),
    "hr": (3600.0, _TIME), "hour": (3600.0, _TIME), "Hz": (1.0, _d(s=-1)),
    # angle
    "rad": (1.0, _ANG), "mrad": (1e-3, _ANG), "urad": (1e-6, _ANG), "µrad": (1e-6, _ANG), "deg": (_DEG, _ANG),
    "°": (_DEG, _ANG), "arcmin": (_DEG / 60.0, _ANG), "arcsec": (_DEG / 3600.0, _ANG),
    # acceleration: standard gravity and the gal (1 cm/s^2)
    "g": (_G0, _ACC), "mg": (_G0 * 1e-3, _ACC), "ug": (_G0 * 1e-6, _ACC), "µg": (_G0 * 1e-6, _ACC),
    "Gal": (1e-2, _ACC), "mGal": (1e-5, _ACC), "uGal": (1e-8, _ACC), "µGal": (1e-8, _ACC),
    # magnetic flux density
    "T": (1.0, _MAG), "mT": (1e-3, _MAG), "uT": (1e-6, _MAG), "µT": (1e-6, _MAG), "nT": (1e-9, _MAG),
    "G": (1e-4, _MAG), "mG": (1e-7, _MAG),
    # ratios
    "ppm": (1e-6, _ONE), "ppb": (1e-9, _ONE), "%": (1e-2, _ONE), "1": (1.0, _ONE),
}
_ALIASES = {"μm": "µm", "μrad": "µrad", "μg": "µg", "μGal": "µGal", "μT": "µT", "hrs": "hr", "degree": "deg",
            "degrees": "deg"}


class UnitError(ValueError):
    """A unit that cannot be parsed, or a value of the wrong dimension (the message is one line)."""


_NUM = r"[+-]?(?:inf(?:inity)?|nan|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)"
_TOKEN = re.compile(r"\s*(?:(?P<sqrt>sqrt\s*\(|√)|(?P<op>[*/·()^])|(?P<num>[+-]?\d+(?:\.\d*)?(?:/\d+)?)"
                    r"|(?P<sym>[A-Za-zµμ°%][A-Za-z0-9_µμ°%]*))")


def _tokens(text: str):
    pos, out = 0, []
    text = text.strip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            raise UnitError(f"cannot read the unit '{text}' at '{text[pos:].strip()}'")
        for kind in ("sqrt", "op", "num", "sym"):
            if m.group(kind) is not None:
                out.append((kind, m.group(kind).replace(" ", "")))
                break
        pos = m.end()
    return out


class _Parser:
    def __init__(self, text):
        self.text = text
        self.toks = _tokens(text)
        self.i = 0

    def peek(self):
        return self.toks[self.i] if self.i < len(self.toks) else (None, None)

    def take(self):
        t = self.peek()
        self.i += 1
        return t

    def unit(self):
        f, d = self.term()
        while True:
            kind, val = self.peek()
            if kind == "op" and val in "/*·":
                self.take()
                f2, d2 = self.term()
                if val == "/":
                    f, d = f / f2, _sub(d, d2)
                else:
                    f, d = f * f2, _add(d, d2)
            elif kind in ("sym", "sqrt", "num") or (kind == "op" and val == "("):
                f2, d2 = self.term()          # juxtaposition: a product ("N m", "m s^-2")
                f, d = f * f2, _add(d, d2)
            else:
                return f, d

    def term(self):
        kind, val = self.take()
        if kind == "sqrt":
            if val.startswith("sqrt"):
                f, d = self.unit()
                if self.take() != ("op", ")"):
                    raise UnitError(f"unit '{self.text}': sqrt( without its closing bracket")
            else:
                f, d = self.atom_or_group()
            f, d = math.sqrt(f), _mul(d, Fraction(1, 2))
        elif kind == "op" and val == "(":
            f, d = self.unit()
            if self.take() != ("op", ")"):
                raise UnitError(f"unit '{self.text}': '(' without its closing bracket")
        elif kind == "sym" or (kind == "num" and val == "1"):
            f, d = _atom(val, self.text)
        else:
            raise UnitError(f"cannot read the unit '{self.text}'" + (f" at '{val}'" if val else ""))
        if self.peek() == ("op", "^"):
            self.take()
            k, v = self.take()
            if k == "op" and v == "(":
                k, v = self.take()
                if self.take() != ("op", ")"):
                    raise UnitError(f"unit '{self.text}': '^(' without its closing bracket")
            if k != "num":
                raise UnitError(f"unit '{self.text}': '^' must be followed by a number")
            p = Fraction(v)
            f, d = f ** float(p), _mul(d, p)
        return f, d

    def atom_or_group(self):
        kind, val = self.peek()
        if kind == "op" and val == "(":
            self.take()
            f, d = self.unit()
            if self.take() != ("op", ")"):
                raise UnitError(f"unit '{self.text}': '(' without its closing bracket")
            return f, d
        self.take()
        if kind != "sym":
            raise UnitError(f"unit '{self.text}': '√' must be followed by a unit")
        return _atom(val, self.text)


def _atom(sym, text):
    sym = _ALIASES.get(sym, sym)
    if sym in ("rtHz", "sqrtHz"):
        return 1.0, _d(s=Fraction(-1, 2))
    if sym in UNITS:
        return UNITS[sym]
    raise UnitError(f"unknown unit '{sym}' in '{text}' (known: {', '.join(sorted(UNITS, key=str.lower))}, rtHz)")


def _add(a, b):
    return tuple(x + y for x, y in zip(a, b))


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _mul(a, k):
    return tuple(x * k for x in a)


_CACHE: dict[str, tuple[float, tuple]] = {}


def parse_unit(text: str) -> tuple[float, tuple]:
    """(SI factor, dimension) of a unit expression; '' is dimensionless."""
    text = text.strip()
    if text in ("", "-", "–"):
        return 1.0, _ONE
    if text not in _CACHE:
        p = _Parser(text)
        f, d = p.unit()
        if p.i != len(p.toks):
            raise UnitError(f"cannot read the unit '{text}'")
        _CACHE[text] = (f, d)
    return _CACHE[text]


def dimension_text(d) -> str:
    """A dimension as SI base units, e.g. 'rad s^-1/2', 'm s^-2', '1'."""
    parts = []
    for i in (2, 0, 3, 1):            # rad m T s
        ax, p = _AXES[i], d[i]
        if p == 0:
            continue
        parts.append(ax if p == 1 else f"{ax}^{p}")
    return " ".join(parts) or "1"


def split_value(text: str) -> tuple[float, str]:
    """'15 mGal' -> (15.0, 'mGal'); '1e-3' -> (0.001, '')."""
    m = re.match(rf"^\s*({_NUM})\s*(.*?)\s*$", text, re.IGNORECASE)
    if not m:
        raise UnitError(f"'{text}' is not a number with a unit (e.g. \"15 mGal\", \"0.1 deg/sqrt(h)\")")
    return float(m.group(1)), m.group(2)


def convert(text: str, to_unit: str) -> float:
    """The value of ``text`` ('15 mGal') in ``to_unit`` ('mg'); a bare number is taken as already
    in ``to_unit``. Raises UnitError (one line) for an unknown unit or another dimension."""
    value, unit = split_value(text)
    if not unit:
        return value
    f_from, d_from = parse_unit(unit)
    f_to, d_to = parse_unit(to_unit)
    if d_from != d_to:
        raise UnitError(f"'{text}' is in {dimension_text(d_from)}, not convertible to {to_unit} "
                        f"({dimension_text(d_to)})")
    return value * f_from / f_to


def to_si(value: float, unit: str) -> tuple[float, str]:
    """(value in SI base units, the SI unit as text) of ``value`` ``unit``."""
    f, d = parse_unit(unit)
    return value * f, dimension_text(d)
