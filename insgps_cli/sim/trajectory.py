"""Reference trajectories and their exact ideal IMU data (SPEC §7.1, §7.2).

A trajectory is a list of segments; within each segment the horizontal ground speed changes at a
constant longitudinal acceleration, the track heading at a constant turn rate, the vertical rate
ramps linearly to a target climb rate, and roll/pitch ramp linearly to their targets. The body
yaw equals the track heading. Position comes from the exact kinematics
``lat' = v_N/(R_M+h), lon' = v_E/((R_N+h) cos lat), h' = -v_D`` integrated with DOP853
(rtol 1e-12), piece by piece between the breakpoints where a rate changes.

The ideal IMU follows SPEC §7.2:
``f_ib^b = C_n^b [a^n + (2 w_ie^n + w_en^n) x v^n - g^n]`` and
``w_ib^b = C_n^b (w_ie^n + w_en^n) + w_nb^b``; increments over (t[k-1], t[k]] are integrated with
8-point Gauss-Legendre quadrature on each smooth piece (intervals that straddle a breakpoint are
split there), which is exact to rounding for the circle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import earth, rotation
from ..errors import ConfigError, UsageError

DEG = math.pi / 180.0


@dataclass(frozen=True)
class Segment:
    duration: float                 # s
    accel: float = 0.0              # longitudinal acceleration of the horizontal ground speed [m/s^2]
    turn_rate: float = 0.0          # track/yaw rate [rad/s], positive = clockwise seen from above (NED)
    climb_rate: float | None = None  # target vertical rate, up positive [m/s]; None = keep
    pitch: float | None = None      # target pitch [rad]; None = keep
    roll: float | None = None       # target roll [rad]; None = keep
    ramp: float = 2.0               # time to reach the climb/pitch/roll targets [s]


@dataclass(frozen=True)
class Trajectory:
    lat0: float
    lon0: float
    h0: float
    heading0: float
    speed0: float
    segments: tuple[Segment, ...]
    roll0: float = 0.0
    pitch0: float = 0.0
    climb0: float = 0.0
    name: str = "custom"
    params: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(sum(s.duration for s in self.segments))


# --- scenarios ---------------------------------------------------------------------------------
CIRCLE_SPEED = 300.0
CIRCLE_PERIOD = 300.0 * math.pi
DEFAULT_START = (36.5 * DEG, 2.9 * DEG, 3000.0)  # SPEC §7.1 (near Blida)

SCENARIOS = ("circle", "straight", "figure8", "static", "car", "profile")


def scenario(name: str, *, lat=None, lon=None, h=None, heading=None, speed=None, duration=None,
             profile_path=None) -> Trajectory:
    """Build a named scenario. Angles in radians, speeds in m/s, durations in s; None = default."""
    if name == "profile":  # [initial] of the file supplies what the caller leaves at None
        if duration is not None and not duration > 0:
            raise UsageError(f"duration must be positive, not {duration}")
        if profile_path is None:
            raise UsageError("scenario 'profile' needs a profile file: insgps generate profile FILE -o OUT")
        return load_profile(profile_path, lat=lat, lon=lon, h=h, heading=heading, speed=speed)
    lat = DEFAULT_START[0] if lat is None else lat
    lon = DEFAULT_START[1] if lon is None else lon
    h = DEFAULT_START[2] if h is None else h
    heading = 0.0 if heading is None else heading
    if duration is not None and not duration > 0:
        raise UsageError(f"duration must be positive, not {duration}")
    if name == "circle":
        v = CIRCLE_SPEED if speed is None else speed
        T = CIRCLE_PERIOD if duration is None else duration
        segs = (Segment(T, turn_rate=2.0 * math.pi / CIRCLE_PERIOD),)
        return Trajectory(lat, lon, h, heading, v, segs, name=name,
                          params={"speed": v, "turn_rate": 2.0 * math.pi / CIRCLE_PERIOD, "duration": T})
    if name == "straight":
        v = 20.0 if speed is None else speed
        T = 300.0 if duration is None else duration
        a = 1.0
        acc = min(0.1 * T, 20.0)   # accelerate by up to 20 m/s, cruise, then decelerate back
        segs = (Segment(0.2 * T), Segment(acc, accel=a), Segment(0.0), Segment(acc, accel=-a), Segment(0.2 * T))
        segs = _fill(segs, T)
        return Trajectory(lat, lon, h, heading, v, segs, name=name, params={"speed": v, "accel": a, "duration": T})
    if name == "figure8":
        v = 50.0 if speed is None else speed
        loop = 120.0
        T = 2 * loop if duration is None else duration
        w = 2.0 * math.pi / loop
        segs, tt, sign = [], 0.0, 1.0
        while tt < T - 1e-9:
            d = min(loop, T - tt)
            segs.append(Segment(d, turn_rate=sign * w))
            tt += d
            sign = -sign
        return Trajectory(lat, lon, h, heading, v, tuple(segs), name=name,
                          params={"speed": v, "loop_period": loop, "duration": T})
    if name == "car":
        v = CAR_SPEED if speed is None else speed
        T = 600.0 if duration is None else duration
        return Trajectory(lat, lon, h, heading, 0.0, car_segments(v, T), name=name,
                          params={"speed": v, "duration": T, "odometer": True, "block_s": CAR_BLOCK})
    if name == "static":
        T = 600.0 if duration is None else duration
        return Trajectory(lat, lon, h, heading, 0.0 if speed is None else speed, (Segment(T),), name=name,
                          params={"duration": T})
    raise UsageError(f"unknown scenario '{name}' (choose from: {', '.join(SCENARIOS)})")


CAR_SPEED = 15.0     # m/s, the car scenario's cruise speed
CAR_BLOCK = 120.0    # s, one block of the car's drive (repeated)


def car_segments(v: float, T: float) -> tuple:
    """A car on flat ground, body yaw = track (no sideslip, no roll or pitch): 30 s parked, then
    blocks of CAR_BLOCK s (start in 10 s, cruise, a 90 deg right turn, cruise, stop for 10 s, start,
    a 90 deg left turn, cruise, brake to a stop), cut at T (a cut block leaves the car moving)."""
    a = v / 10.0
    block = [Segment(10.0, accel=a), Segment(20.0), Segment(10.0, turn_rate=math.pi / 2 / 10.0), Segment(15.0),
             Segment(10.0, accel=-a), Segment(10.0), Segment(10.0, accel=a),
             Segment(12.0, turn_rate=-math.pi / 2 / 12.0), Segment(13.0), Segment(10.0, accel=-a)]
    segs, t = [Segment(min(30.0, T))], min(30.0, T)
    while t < T - 1e-9:
        for s in block:
            d = min(s.duration, T - t)
            if d <= 1e-9:
                break
            segs.append(Segment(d, accel=s.accel, turn_rate=s.turn_rate))
            t += d
    return tuple(segs)


def _fill(segs, T):
    """Make the cruise segment of `straight` take up whatever time the others leave."""
    fixed = segs[0].duration + segs[1].duration + segs[3].duration + segs[4].duration
    mid = max(T - fixed, 0.0)
    out = [segs[0], segs[1], Segment(mid), segs[3], segs[4]]
    return tuple(s for s in out if s.duration > 0)


_PROFILE_SEGMENT_KEYS = {"duration": "s", "accel": "m/s^2", "turn_rate": "deg/s", "climb_rate": "m/s",
                         "pitch": "deg", "roll": "deg", "ramp": "s"}
_PROFILE_INITIAL_KEYS = {"lat": "deg", "lon": "deg", "height": "m", "heading": "deg", "speed": "m/s",
                         "roll": "deg", "pitch": "deg", "climb_rate": "m/s"}


def load_profile(path, *, lat=None, lon=None, h=None, heading=None, speed=None) -> Trajectory:
    """Read a TOML manoeuvre profile (see formats/profile.md). Command-line values override [initial]."""
    import tomllib

    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(path, None, "profile file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(path, None, f"cannot read profile: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, None, f"invalid TOML: {e}") from None
    unknown = set(doc) - {"initial", "segment"}
    if unknown:
        raise ConfigError(path, sorted(unknown)[0], "unknown key (expected [initial] and [[segment]])")
    init = doc.get("initial", {})
    if not isinstance(init, dict):
        raise ConfigError(path, "initial", "must be a table")
    for k, v in init.items():
        if k not in _PROFILE_INITIAL_KEYS:
            raise ConfigError(path, f"initial.{k}", f"unknown key (known: {', '.join(_PROFILE_INITIAL_KEYS)})")
        _number(path, f"initial.{k}", v)
    segs_doc = doc.get("segment")
    if not isinstance(segs_doc, list) or not segs_doc:
        raise ConfigError(path, "segment", "the profile needs at least one [[segment]] with a duration")
    segs = []
    for i, s in enumerate(segs_doc):
        if not isinstance(s, dict):
            raise ConfigError(path, f"segment[{i}]", "must be a table")
        for k, v in s.items():
            if k not in _PROFILE_SEGMENT_KEYS:
                raise ConfigError(path, f"segment[{i}].{k}",
                                  f"unknown key (known: {', '.join(_PROFILE_SEGMENT_KEYS)})")
            _number(path, f"segment[{i}].{k}", v)
        if "duration" not in s:
            raise ConfigError(path, f"segment[{i}].duration", "missing")
        if not s["duration"] > 0:
            raise ConfigError(path, f"segment[{i}].duration", f"must be positive, not {s['duration']}")
        if "ramp" in s and not s["ramp"] > 0:
            raise ConfigError(path, f"segment[{i}].ramp", f"must be positive, not {s['ramp']}")
        for ang in ("pitch", "roll"):
            if ang in s and abs(s[ang]) >= 89.0:
                raise ConfigError(path, f"segment[{i}].{ang}", "must be within ±89 deg")
        segs.append(Segment(
            duration=float(s["duration"]), accel=float(s.get("accel", 0.0)),
            turn_rate=float(s.get("turn_rate", 0.0)) * DEG,
            climb_rate=None if "climb_rate" not in s else float(s["climb_rate"]),
            pitch=None if "pitch" not in s else float(s["pitch"]) * DEG,
            roll=None if "roll" not in s else float(s["roll"]) * DEG,
            ramp=float(s.get("ramp", 2.0))))
    pick = lambda cli, key, default, scale=1.0: cli if cli is not None else (  # noqa: E731
        float(init[key]) * scale if key in init else default)
    traj = Trajectory(
        lat0=pick(lat, "lat", DEFAULT_START[0], DEG), lon0=pick(lon, "lon", DEFAULT_START[1], DEG),
        h0=pick(h, "height", DEFAULT_START[2]), heading0=pick(heading, "heading", 0.0, DEG),
        speed0=pick(speed, "speed", 0.0), segments=tuple(segs),
        roll0=float(init.get("roll", 0.0)) * DEG, pitch0=float(init.get("pitch", 0.0)) * DEG,
        climb0=float(init.get("climb_rate", 0.0)), name="profile", params={"profile": str(path)})
    # the horizontal speed must stay non-negative
    v = traj.speed0
    for i, s in enumerate(traj.segments):
        v += s.accel * s.duration
        if v < -1e-9:
            raise ConfigError(path, f"segment[{i}].accel", f"makes the ground speed negative ({v:.3f} m/s)")
    return traj


def _number(path, key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(path, key, f"must be a finite number, not {v!r}")


# --- kinematics --------------------------------------------------------------------------------
class _Kinematics:
    """Piecewise-analytic speed, heading, vertical rate, roll and pitch with their derivatives."""

    def __init__(self, traj: Trajectory):
        n = len(traj.segments)
        self.t_start = np.zeros(n)
        self.v0 = np.zeros(n)
        self.psi0 = np.zeros(n)
        self.acc = np.zeros(n)
        self.rate = np.zeros(n)
        # ramped quantities: value at segment start, target, ramp time
        self.c0, self.c1, self.cr = np.zeros(n), np.zeros(n), np.ones(n)
        self.r0, self.r1, self.rr = np.zeros(n), np.zeros(n), np.ones(n)
        self.p0, self.p1, self.pr = np.zeros(n), np.zeros(n), np.ones(n)
        t, v, psi, c, r, p = 0.0, traj.speed0, traj.heading0, traj.climb0, traj.roll0, traj.pitch0
        bps = set()
        for i, s in enumerate(traj.segments):
            self.t_start[i], self.v0[i], self.psi0[i] = t, v, psi
            self.acc[i], self.rate[i] = s.accel, s.turn_rate
            ramp = min(s.ramp, s.duration)
            for name, cur, tgt in (("c", c, s.climb_rate), ("r", r, s.roll), ("p", p, s.pitch)):
                tgt = cur if tgt is None else tgt
                getattr(self, name + "0")[i], getattr(self, name + "1")[i] = cur, tgt
                getattr(self, name + "r")[i] = ramp
                if tgt != cur and ramp < s.duration:
                    bps.add(t + ramp)
            c = self.c1[i]
            r = self.r1[i]
            p = self.p1[i]
            t += s.duration
            v += s.accel * s.duration
            psi += s.turn_rate * s.duration
            if i < n - 1:
                bps.add(t)
        self.end = t
        self.breakpoints = np.array(sorted(bps))

    def __call__(self, t):
        t = np.asarray(t, dtype=float)
        i = np.clip(np.searchsorted(self.t_start, t, side="right") - 1, 0, len(self.t_start) - 1)
        tau = t - self.t_start[i]
        V = self.v0[i] + self.acc[i] * tau
        Vd = self.acc[i]
        psi = self.psi0[i] + self.rate[i] * tau
        psid = self.rate[i]
        out = {"V": V, "Vd": np.broadcast_to(Vd, t.shape), "psi": psi, "psid": np.broadcast_to(psid, t.shape)}
        for name in ("c", "r", "p"):
            x0, x1, tr = getattr(self, name + "0")[i], getattr(self, name + "1")[i], getattr(self, name + "r")[i]
            frac = np.clip(tau / tr, 0.0, 1.0)
            out[name] = x0 + (x1 - x0) * frac
            out[name + "d"] = np.where(tau < tr, (x1 - x0) / tr, 0.0)
        return out


def _vel_acc(k):
    cps, sps = np.cos(k["psi"]), np.sin(k["psi"])
    v = np.stack([k["V"] * cps, k["V"] * sps, -k["c"]], axis=-1)
    a = np.stack([k["Vd"] * cps - k["V"] * k["psid"] * sps, k["Vd"] * sps + k["V"] * k["psid"] * cps, -k["cd"]], axis=-1)
    return v, a


def _omega_nb_b(k):
    """Body rate relative to NED from Euler rates ([T] eq. I-22, SPEC §1.7)."""
    r, p = k["r"], k["p"]
    rd, pd, yd = k["rd"], k["pd"], k["psid"]
    return np.stack([rd - yd * np.sin(p),
                     pd * np.cos(r) + yd * np.sin(r) * np.cos(p),
                     -pd * np.sin(r) + yd * np.cos(r) * np.cos(p)], axis=-1)


class Wander:
    """A drawn realisation of a vehicle's small motion off its path (sideslip, suspension): a
    position offset in NED, ``dr_j(t) = e(V) sum_k a_jk / w_jk sin(w_jk t + phi_jk)``, whose rate
    ``sum_k a_jk cos(...)`` is a sum of sinusoids of random phase with ``sum_k a_jk^2 / 2 = sigma_j^2``
    (j = N, E, D; sigma_N = sigma_E = the lateral sigma, so any horizontal body axis sees it), and
    ``e(V) = 1 - exp(-(V / v0)^2)`` fades it out as the path's ground speed V goes to zero (a parked
    car stands still). Velocity and acceleration are its exact first and second time derivatives,
    so the IMU data stay exact for the trajectory actually driven. Frequencies are stratified over
    (0, bandwidth]: the expected autocorrelation of the rate is sigma^2 sinc(2 bandwidth tau), zero
    at multiples of 1 / (2 bandwidth) (white at that sampling rate).

    ``still_amp`` (optional, (3, K)): the standstill jitter (engine idle), the same sinusoids with
    these amplitudes weighted by ``1 - e(V)`` instead (sigma_still on every NED axis while parked,
    blending into the driving motion through the fade-out)."""

    def __init__(self, omega, amp, phase, v0, still_amp=None):
        self.omega = np.asarray(omega, dtype=float)    # (3, K) rad/s
        self.amp = np.asarray(amp, dtype=float)        # (3, K) m/s
        self.phase = np.asarray(phase, dtype=float)    # (3, K) rad
        self.v0 = float(v0)
        self.still_amp = None if still_amp is None else np.asarray(still_amp, dtype=float)

    @classmethod
    def draw(cls, sigma_lateral, sigma_vertical, bandwidth, components, v0, rng, sigma_still=0.0):
        k = int(components)
        u = rng.uniform(0.25, 0.75, (3, k))
        omega = 2.0 * math.pi * bandwidth * (np.arange(k)[None, :] + u) / k
        sig = np.array([sigma_lateral, sigma_lateral, sigma_vertical], dtype=float)
        amp = np.broadcast_to(sig[:, None] * math.sqrt(2.0 / k), (3, k)).copy()
        still = np.full((3, k), float(sigma_still) * math.sqrt(2.0 / k)) if sigma_still > 0 else None
        return cls(omega, amp, rng.uniform(0.0, 2.0 * math.pi, (3, k)), v0, still)

    def _sum(self, t, amp):
        p = np.zeros(t.shape + (3,))
        pd = np.zeros_like(p)
        pdd = np.zeros_like(p)
        for j in range(3):
            for w, a, ph in zip(self.omega[j], amp[j], self.phase[j]):
                arg = w * t + ph
                sn, cs = np.sin(arg), np.cos(arg)
                p[..., j] += (a / w) * sn
                pd[..., j] += a * cs
                pdd[..., j] -= (a * w) * sn
        return p, pd, pdd

    def __call__(self, t, V, Vd):
        """(dr, dv, da) in NED (..., 3) at times t with path speed V and its rate Vd (Vd' = 0 within a segment)."""
        t = np.asarray(t, dtype=float)
        p, pd, pdd = self._sum(t, self.amp)
        x = np.exp(-(V / self.v0) ** 2)
        e = (1.0 - x)[..., None]
        e1 = (2.0 * V * Vd / self.v0 ** 2 * x)[..., None]
        e2 = (2.0 * Vd ** 2 / self.v0 ** 2 * x * (1.0 - 2.0 * V ** 2 / self.v0 ** 2))[..., None]
        r, v, a = e * p, e1 * p + e * pd, e2 * p + 2.0 * e1 * pd + e * pdd
        if self.still_amp is not None:     # weight 1 - e: its derivatives are -e1, -e2
            q, qd, qdd = self._sum(t, self.still_amp)
            r = r + (1.0 - e) * q
            v = v - e1 * q + (1.0 - e) * qd
            a = a - e2 * q - 2.0 * e1 * qd + (1.0 - e) * qdd
        return r, v, a


class TrajectoryModel:
    """Continuous truth of a :class:`Trajectory`: position by ODE, everything else analytic;
    ``wander`` (a :class:`Wander`) adds the vehicle's small motion off the path analytically."""

    def __init__(self, traj: Trajectory, wander: Wander | None = None):
        self.traj = traj
        self.wander = wander
        self.kin = _Kinematics(traj)
        edges = np.concatenate([[0.0], self.kin.breakpoints[(self.kin.breakpoints > 0)
                                                            & (self.kin.breakpoints < traj.duration)],
                                [traj.duration]])
        self.edges = edges
        self.sols = []
        y = np.array([traj.lat0, traj.lon0, traj.h0])
        for a, b in zip(edges[:-1], edges[1:]):
            from scipy.integrate import solve_ivp   # lazy: 0.6 s of import, only for numeric profiles

            sol = solve_ivp(self._rhs, (a, b), y, method="DOP853", rtol=1e-12, atol=[1e-15, 1e-15, 1e-9],
                            dense_output=True)
            if not sol.success:  # pragma: no cover - DOP853 does not fail on these smooth problems
                raise RuntimeError(sol.message)
            self.sols.append(sol.sol)
            y = sol.y[:, -1]

    def _rhs(self, t, y):
        k = self.kin(np.atleast_1d(t))
        v, _ = _vel_acc(k)
        lat, h = y[0], y[2]
        rm, rn = earth.radii_s(lat)
        return [v[0, 0] / (rm + h), v[0, 1] / ((rn + h) * math.cos(lat)), -v[0, 2]]

    def position(self, t, k=None):
        t = np.asarray(t, dtype=float)
        piece = np.clip(np.searchsorted(self.edges, t, side="right") - 1, 0, len(self.sols) - 1)
        out = np.empty((3,) + t.shape)
        for j in np.unique(piece):
            m = piece == j
            out[:, m] = self.sols[j](t[m])
        if self.wander is not None:
            # the offset in metres onto the path's geodetic position (the radii at the path's point:
            # the neglected terms, offset x its own rate / R^2, are ~1e-20 rad/s)
            k = self.kin(t) if k is None else k
            dr = self.wander(t, k["V"], k["Vd"])[0]
            rm, rn = earth.radii(out[0])
            lat0, h0 = out[0].copy(), out[2].copy()
            out[0] = lat0 + dr[..., 0] / (rm + h0)
            out[1] = out[1] + dr[..., 1] / ((rn + h0) * np.cos(lat0))
            out[2] = h0 - dr[..., 2]
        return out[0], out[1], out[2]

    def _vel_acc(self, k, t):
        v, a = _vel_acc(k)
        if self.wander is not None:
            _, dv, da = self.wander(t, k["V"], k["Vd"])
            v, a = v + dv, a + da
        return v, a

    def state(self, t):
        """Truth at times t: dict with lat, lon, h, vel (…,3), acc (…,3), quat (…,4), omega_nb_b."""
        t = np.asarray(t, dtype=float)
        k = self.kin(t)
        lat, lon, h = self.position(t, k)
        v, a = self._vel_acc(k, t)
        q = rotation.euler_to_quat(k["r"], k["p"], k["psi"])
        return {"lat": lat, "lon": lon, "h": h, "vel": v, "acc": a, "quat": q, "omega_nb_b": _omega_nb_b(k),
                "roll": k["r"], "pitch": k["p"], "yaw": k["psi"]}

    def imu_rates(self, t):
        """Ideal (f_ib^b, w_ib^b) at times t (SPEC §7.2)."""
        s = self.state(t)
        return ideal_imu_from_state(s["lat"], s["h"], s["vel"], s["acc"], s["quat"], s["omega_nb_b"])

    def imu_increments(self, t_edges, chunk=65536, nodes=4, fast: bool | None = None):
        """Exact increments (dtheta, dv) over consecutive intervals (t_edges[k], t_edges[k+1]].

        Gauss-Legendre with `nodes` points per smooth piece: the integrands are smooth on the scale
        of one IMU step, so 4 nodes (exact for degree-7 polynomials) already agree with SPEC's 8 to
        rounding (tests/test_trajectory.py checks it); 8 costs twice the time. ``fast``: the choice
        below made by the caller (None: from these edges); the generator in time chunks passes the
        whole log's, so that every chunk integrates as the whole log would."""
        t_edges = np.asarray(t_edges, dtype=float)
        n = len(t_edges) - 1
        dth = np.empty((n, 3))
        dv = np.empty((n, 3))
        xg, wg = np.polynomial.legendre.leggauss(nodes)
        # latitude and height change by ~1e-7 rad and centimetres over one IMU step: evaluate them at
        # the interval edges and interpolate linearly to the nodes (error ~ lat'' dt^2/8 ~ 1e-12 rad,
        # far below what the earth-rate and gravity terms can feel); everything else is analytic
        # (only for IMU-like steps of at most 0.05 s; longer intervals evaluate the ODE at every node)
        if fast is None:
            fast = n > 0 and float(np.max(np.diff(t_edges))) <= 0.05
        fast = bool(fast) and n > 0
        if fast:
            lat_e, _, h_e = self.position(t_edges)
        for s0 in range(0, n, chunk):
            s1 = min(n, s0 + chunk)
            a, b = t_edges[s0:s1], t_edges[s0 + 1:s1 + 1]
            edges = (lat_e[s0:s1], lat_e[s0 + 1:s1 + 1], h_e[s0:s1], h_e[s0 + 1:s1 + 1]) if fast else None
            f, w = self._quad(a, b, xg, wg, edges=edges)
            dv[s0:s1], dth[s0:s1] = f, w
        # intervals straddling a breakpoint: integrate each smooth piece separately
        # (an interval may hold several breakpoints: cut it at all of them)
        bps = self.kin.breakpoints
        if len(bps):
            ia = np.searchsorted(t_edges, bps, side="right") - 1   # interval containing bp
            ok = (ia >= 0) & (ia < n)
            ok[ok] &= (t_edges[ia[ok]] < bps[ok]) & (bps[ok] < t_edges[ia[ok] + 1])
            for k in np.unique(ia[ok]):
                cuts = np.concatenate([[t_edges[k]], bps[ok & (ia == k)], [t_edges[k + 1]]])
                f, w = self._quad(cuts[:-1], cuts[1:], xg, wg)
                dv[k], dth[k] = f.sum(axis=0), w.sum(axis=0)
        return dth, dv

    def _quad(self, a, b, xg, wg, edges=None):
        half = 0.5 * (b - a)
        mid = 0.5 * (b + a)
        tn = mid[:, None] + half[:, None] * xg[None, :]          # (m, nodes) nodes
        if edges is None:
            f, w = self.imu_rates(tn)
        else:
            la, lb, ha, hb = edges
            frac = 0.5 * (1.0 + xg)[None, :]
            lat = la[:, None] + (lb - la)[:, None] * frac
            h = ha[:, None] + (hb - ha)[:, None] * frac
            k = self.kin(tn)
            v, acc = self._vel_acc(k, tn)
            cbn = rotation.euler_to_dcm(k["r"], k["p"], k["psi"])
            f, w = ideal_imu_from_dcm(lat, h, v, acc, cbn, _omega_nb_b(k))
        return (np.einsum("j,mjk->mk", wg, f) * half[:, None],
                np.einsum("j,mjk->mk", wg, w) * half[:, None])


def ideal_imu_from_state(lat, h, vel, acc, quat, omega_nb_b):
    """f_ib^b = C_n^b [a + (2 w_ie + w_en) x v - g],  w_ib^b = C_n^b (w_ie + w_en) + w_nb^b."""
    return ideal_imu_from_dcm(lat, h, vel, acc, rotation.quat_to_dcm(quat), omega_nb_b)


def ideal_imu_from_dcm(lat, h, vel, acc, cbn, omega_nb_b):
    """As :func:`ideal_imu_from_state` with the attitude given as C_b^n."""
    wie = earth.earth_rate_ned(lat)
    wen = earth.transport_rate_ned(lat, h, vel)
    g = earth.gravity_ned(lat, h)
    f_n = acc + np.cross(2.0 * wie + wen, vel) - g
    f_b = np.einsum("...ji,...j->...i", cbn, f_n)
    w_b = np.einsum("...ji,...j->...i", cbn, wie + wen) + omega_nb_b
    return f_b, w_b
