"""The model-hybrid compliance (MHCC) controller of eq. 7-12, in plain numpy and Python floats.

One object, one `step(pose, wrench, action) -> tcp_increment`: the same code runs in the
simulation (app.sim), in the artefact runtime (step 6) and on a robot. This module imports
nothing but numpy and the standard library, on purpose.

Conventions (docs/method.md, "The MHCC controller"):

- pose r = [x, y, z, th_x, th_y, th_z] of the TCP {R} in the hole frame {H}: origin on the hole's
  nominal axis at its top surface, Z along the axis pointing out of the hole. Orientation as
  intrinsic x-y-z Euler angles, R = Rx(th_x) Ry(th_y) Rz(th_z); the tool's z axis points from the
  peg tip towards the flange. Metres and radians.
- wrench = [F, M] read by the wrist sensor {S}: the wrench the tool (peg) exerts on the flange, in
  the sensor frame (= tool axes), moments about the sensor origin. A free-hanging tool reads its
  weight (F pointing down). `gravity_compensate` removes the tool's own weight when the tool mass
  is configured, so that what remains is the contact wrench on the peg.
- {A}: on the peg axis at the middle of the inserted length l, axes of {H}. The depth estimate
  l = clip(-z_tip, 0, L) uses only the pose and the tool offsets, never the geometry.

The step, for action a in [-1, 1]^6:

    w     = low-pass(wrench)   (first order, `wrench_filter_hz`; `read`)
    F_c   = gravity_compensate(w)                            sensor frame, about {S}
    F_dec = DO(F_c):  F_A = R F_c,  M_A = R M_c + (p_S - p_A) x F_A             (eq. 7)
    K_eff = (1 + a) o K                                                           (eq. 12)
    dp_c  = K_eff o (F_dec - F_ref),  F_ref = [0, 0, F_ref_z, 0, 0, 0]            (eq. 9)
    DS:   dt_R = dt_A + dtheta x (p_R - p_A),  dtheta about {A}                   (eq. 8)
    feed: dt_R,z -= min(v_feed * T, L - l)   (a constant-speed feed along -Z of {H} that stops at
          full depth, `stop_at_depth`; the peg is then held at l = L, the end stage)
    dr    = clip([dt_R, E(theta)^-1 dtheta], -max_increment, max_increment)

The rotation increment is converted to Euler-angle increments with the exact rate matrix E, so
that a rotation about {A} stays a rotation about {A} at any tilt. The arithmetic is written on
Python floats: for 3-vectors that is several times faster than numpy, and the controller runs
once per control period inside the RL loop.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

DIMENSIONS = ("x", "y", "z", "alpha", "beta", "gamma")


def reject_unknown_fields(cls: type, d: dict, what: str) -> None:
    """Refuse keys of `d` that are not fields of the dataclass `cls`: a config read back from JSON
    with a misspelt key must fail, not fall back to a default. Shared by every config's `from_dict`."""
    unknown = sorted(set(d) - {f.name for f in fields(cls)})
    if unknown:
        raise ValueError(f"{what}: unknown field {', '.join(unknown)}")


@dataclass
class ControllerConfig:
    """Everything the controller needs besides its gains; travels as JSON (`to_dict`/`from_dict`)."""

    #: control period T [s] (a real robot's cycle, e.g. 10 ms)
    control_period_s: float = 0.01
    #: constant feed speed along -Z of the hole frame [m/s]
    feed_speed_m_per_s: float = 0.015
    #: reference force F_ref_z [N] of the compliance law (0 for a clearance fit, as in the paper)
    f_ref_z_n: float = 0.0
    #: hole depth L [m]: the depth estimate is clipped to [0, L]
    depth_m: float = 0.03
    #: distance from the sensor origin {S} to the peg tip along the tool axis [m]
    sensor_to_tip_m: float = 0.04
    #: distance from the TCP {R} to the peg tip along the tool axis [m] (0: the TCP is at the tip)
    tcp_to_tip_m: float = 0.0
    #: tool (peg) mass [kg] for gravity compensation of the sensor reading; 0 switches it off
    tool_mass_kg: float = 0.0
    #: distance from the tool's centre of mass to the peg tip along the tool axis [m]
    tool_com_to_tip_m: float = 0.0
    #: gravity [m/s^2], along -Z of the hole frame
    gravity_m_per_s2: float = 9.81
    #: saturation of each TCP increment per control period: m for x, y, z; rad for the angles
    max_increment: tuple[float, ...] = (4e-4, 4e-4, 4e-4, 0.005, 0.005, 0.005)
    #: cutoff [Hz] of the first-order low-pass filter on the wrist wrench, applied to every reading
    #: before DO (a real force controller filters its F/T readings: the sensor's noise would otherwise
    #: go straight into the commanded motion through the gains); 0 switches it off
    wrench_filter_hz: float = 0.0
    #: stop the feed at full depth: the feed increment is limited so that the depth estimate does
    #: not pass L, and the controller then holds the peg there (the end stage of the insertion)
    stop_at_depth: bool = True
    #: DO on (eq. 7); off feeds the raw sensor wrench to the compliance law (an ablation)
    decouple_output: bool = True
    #: DS on (eq. 8); off applies dp_c directly as the TCP increment (an ablation)
    decouple_state: bool = True

    def __post_init__(self) -> None:
        self.max_increment = tuple(float(v) for v in self.max_increment)
        if len(self.max_increment) != 6 or min(self.max_increment) <= 0:
            raise ValueError("max_increment: six positive numbers")
        if self.control_period_s <= 0:
            raise ValueError("control_period_s: must be positive")
        if self.depth_m <= 0:
            raise ValueError("depth_m: must be positive")
        if not (self.wrench_filter_hz >= 0 and math.isfinite(self.wrench_filter_hz)):
            raise ValueError("wrench_filter_hz: must be a finite number >= 0")

    @property
    def filter_coefficient(self) -> float:
        """beta of the low-pass y <- y + beta (x - y): 1 - exp(-2 pi f_c T), 1 when the filter is off."""
        if self.wrench_filter_hz <= 0:
            return 1.0
        return 1.0 - math.exp(-2.0 * math.pi * self.wrench_filter_hz * self.control_period_s)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["max_increment"] = list(self.max_increment)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ControllerConfig":
        reject_unknown_fields(cls, d, "controller config")
        return cls(**d)


@dataclass(frozen=True)
class ObservationScale:
    """Scales of the normalised observation s = [r, F] (12 values), see `observe`."""

    #: lateral TCP position x, y [m] per unit
    lateral_m: float = 1e-3
    #: TCP angles [rad] per unit
    angle_rad: float = math.radians(1.0)
    #: forces [N] per unit
    force_n: float = 10.0
    #: moments [N m] per unit
    moment_nm: float = 1.0
    #: the normalised values are clipped to [-clip, clip]
    clip: float = 10.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ObservationScale":
        return cls(**d)


# ---------------------------------------------------------------------------------------------
# small vector helpers on tuples of floats


def _floats(v) -> list:
    """A sequence (list, tuple, numpy array) as a list of Python floats."""
    if type(v) is np.ndarray:
        return v.reshape(-1).tolist()
    if type(v) is list:
        return v
    return [float(x) for x in v]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _rot(theta) -> tuple:
    """Rows of R = Rx Ry Rz as a 3x3 tuple."""
    cx, cy, cz = math.cos(theta[0]), math.cos(theta[1]), math.cos(theta[2])
    sx, sy, sz = math.sin(theta[0]), math.sin(theta[1]), math.sin(theta[2])
    return (
        (cy * cz, -cy * sz, sy),
        (sx * sy * cz + cx * sz, -sx * sy * sz + cx * cz, -sx * cy),
        (-cx * sy * cz + sx * sz, cx * sy * sz + sx * cz, cx * cy),
    )


def _mul(r, v):
    return (
        r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
        r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
        r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
    )


def _mul_t(r, v):
    return (
        r[0][0] * v[0] + r[1][0] * v[1] + r[2][0] * v[2],
        r[0][1] * v[0] + r[1][1] * v[1] + r[2][1] * v[2],
        r[0][2] * v[0] + r[1][2] * v[1] + r[2][2] * v[2],
    )


def rotation(theta) -> np.ndarray:
    """R = Rx(th_x) Ry(th_y) Rz(th_z): tool axes in the hole frame."""
    return np.array(_rot([float(t) for t in theta]))


def euler_rate_matrix(theta) -> np.ndarray:
    """E with omega = E @ d(theta) for R = Rx Ry Rz (omega in the hole frame)."""
    cx, sx = math.cos(theta[0]), math.sin(theta[0])
    cy, sy = math.cos(theta[1]), math.sin(theta[1])
    # columns: e_x, Rx e_y, Rx Ry e_z
    return np.array([[1.0, 0.0, sy], [0.0, cx, -sx * cy], [0.0, sx, cx * cy]])


def _euler_rates(theta, w) -> tuple:
    """E^-1 w in closed form (singular only at th_y = +-90 degrees)."""
    cx, sx = math.cos(theta[0]), math.sin(theta[0])
    cy, sy = math.cos(theta[1]), math.sin(theta[1])
    # E = [[1, 0, sy], [0, cx, -sx cy], [0, sx, cx cy]]: solve the lower 2x2 first
    tz = (-sx * w[1] + cx * w[2]) / cy
    ty = cx * w[1] + sx * w[2]
    tx = w[0] - sy * tz
    return (tx, ty, tz)


# ---------------------------------------------------------------------------------------------
# the modules of Fig. 1 (b)


@dataclass
class Decoupled:
    """Depth estimation and DO for one reading (positions in the hole frame, tuples of floats)."""

    depth_m: float
    p_tip: tuple
    p_a: tuple
    p_s: tuple
    wrench_comp: tuple  # gravity-compensated sensor wrench (sensor frame, about {S})
    f_dec: tuple  # estimated contact wrench in {A} (hole axes, moments about {A})


def gravity_compensate(wrench, rot, cfg: ControllerConfig) -> tuple:
    """Remove the tool's weight from a sensor reading (sensor frame, moments about {S})."""
    w = _floats(wrench)
    if cfg.tool_mass_kg <= 0:
        return w
    if isinstance(rot, np.ndarray):
        rot = tuple(tuple(row) for row in rot.tolist())
    g = _mul_t(rot, (0.0, 0.0, -cfg.tool_mass_kg * cfg.gravity_m_per_s2))  # weight in tool axes
    arm = (0.0, 0.0, cfg.tool_com_to_tip_m - cfg.sensor_to_tip_m)  # {S} -> COM, tool axes
    m = _cross(arm, g)
    return (w[0] - g[0], w[1] - g[1], w[2] - g[2], w[3] - m[0], w[4] - m[1], w[5] - m[2])


def decouple(pose, wrench, cfg: ControllerConfig) -> Decoupled:
    """Depth estimation, gravity compensation and DO (eq. 7) for one pose and sensor reading."""
    pose = _floats(pose)
    rot = _rot(pose[3:])
    ax = (rot[0][2], rot[1][2], rot[2][2])
    c = cfg.tcp_to_tip_m
    tip = (pose[0] - c * ax[0], pose[1] - c * ax[1], pose[2] - c * ax[2])
    depth = min(max(-tip[2], 0.0), cfg.depth_m)
    h = 0.5 * depth
    p_a = (tip[0] + h * ax[0], tip[1] + h * ax[1], tip[2] + h * ax[2])
    s = cfg.sensor_to_tip_m
    p_s = (tip[0] + s * ax[0], tip[1] + s * ax[1], tip[2] + s * ax[2])
    wc = gravity_compensate(wrench, rot, cfg)
    if cfg.decouple_output:
        f = _mul(rot, wc[:3])
        m = _mul(rot, wc[3:])
        lever = _cross((p_s[0] - p_a[0], p_s[1] - p_a[1], p_s[2] - p_a[2]), f)
        f_dec = (f[0], f[1], f[2], m[0] + lever[0], m[1] + lever[1], m[2] + lever[2])
    else:
        f_dec = wc
    return Decoupled(depth, tip, p_a, p_s, wc, f_dec)


def effective_gains(gains, action) -> np.ndarray:
    """K_eff = (1 + a) o K with a clipped to [-1, 1] (eq. 12)."""
    g = np.asarray(gains, dtype=float)
    if action is None:
        return g.copy()
    return (1.0 + np.clip(np.asarray(action, dtype=float), -1.0, 1.0)) * g


def compliance(f_dec, gains_eff, f_ref) -> tuple:
    """dp_c = diag(K_eff) (F_dec - F_ref) (eq. 9): [dd (m), dtheta about {A} (rad)]."""
    return tuple(float(k) * (float(f) - float(r)) for k, f, r in zip(gains_eff, f_dec, f_ref))


def decouple_state(dp_c, dec: Decoupled, pose, cfg: ControllerConfig) -> tuple:
    """DS (eq. 8): a twist about {A} to a TCP increment [dt_R, d(theta_euler)]."""
    if not cfg.decouple_state:
        return tuple(float(v) for v in dp_c)
    w = (dp_c[3], dp_c[4], dp_c[5])
    arm = (pose[0] - dec.p_a[0], pose[1] - dec.p_a[1], pose[2] - dec.p_a[2])
    v = _cross(w, arm)
    de = _euler_rates((float(pose[3]), float(pose[4])), w)
    return (dp_c[0] + v[0], dp_c[1] + v[1], dp_c[2] + v[2], de[0], de[1], de[2])


def observe(pose, wrench_comp, depth_m: float, scale: ObservationScale) -> np.ndarray:
    """The normalised observation s = [r, F] (float32, 12 values).

    r: x, y per `lateral_m`; z per hole depth L (0 at the top surface, -1 at full insertion for a
    TCP at the tip); angles per `angle_rad`. F: the gravity-compensated wrist wrench, forces per
    `force_n`, moments per `moment_nm`. Clipped to [-clip, clip].
    """
    r, w = _floats(pose), _floats(wrench_comp)
    lat, ang, f, m, c = 1.0 / scale.lateral_m, 1.0 / scale.angle_rad, 1.0 / scale.force_n, 1.0 / scale.moment_nm, scale.clip
    raw = (
        r[0] * lat, r[1] * lat, r[2] / depth_m, r[3] * ang, r[4] * ang, r[5] * ang,
        w[0] * f, w[1] * f, w[2] * f, w[3] * m, w[4] * m, w[5] * m,
    )
    out = np.array(raw, dtype=np.float32)
    np.minimum(out, c, out=out)
    np.maximum(out, -c, out=out)
    return out


def gains_array(gains) -> np.ndarray:
    """Six non-negative gains as an array, from a Gains-like object, a mapping or a sequence."""
    if hasattr(gains, "as_array"):
        arr = np.asarray(gains.as_array(), dtype=float)
    elif isinstance(gains, dict):
        missing = [k for k in DIMENSIONS if k not in gains]
        if missing:
            raise ValueError(f"gains: missing {', '.join(missing)}")
        arr = np.array([float(gains[k]) for k in DIMENSIONS])
    else:
        arr = np.asarray(gains, dtype=float).reshape(-1)
    if arr.shape != (6,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError("gains: six non-negative finite numbers")
    return arr


@dataclass
class MHCCController:
    """The MHCC controller: constant compliance law (action zeros) adapted by revision factors a.

    `gains` is any object with `as_array()` (app.control.etcl.Gains), a mapping with the six
    components, or a sequence of six numbers (m/N for x, y, z; rad/(N m) for the angles).
    After a step, `last` holds the depth estimate and F_dec, `last_gains_eff` the gains used.
    """

    gains: object
    config: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        self.gains_array = gains_array(self.gains)
        self._k = tuple(self.gains_array.tolist())
        #: the reference wrench F_ref of eq. 9 in {A}; the paper's is [0, 0, F_ref_z, 0, 0, 0]
        #: (the critical-gain tuner sets a lateral or tilt preload here)
        self.f_ref = (0.0, 0.0, float(self.config.f_ref_z_n), 0.0, 0.0, 0.0)
        self._lim = self.config.max_increment
        self._feed = -self.config.feed_speed_m_per_s * self.config.control_period_s
        self._beta = self.config.filter_coefficient
        self.last: Decoupled | None = None
        self.last_gains_eff: tuple = self._k
        #: the low-pass filter's state (the filtered wrench), None until the first reading
        self.filtered: tuple | None = None
        #: the wrist sensor's bias (6, sensor frame) subtracted from every reading before the filter:
        #: the tare's offset (app/control/supervisor.py, step 17); None: no tare
        self.wrench_offset: tuple | None = None

    def reset(self) -> None:
        """Forget the previous reading, the filter's state and the tare's offset (a new insertion)."""
        self.last, self.filtered, self.wrench_offset = None, None, None

    def read(self, pose, wrench) -> Decoupled:
        """Filter one sensor reading (the low-pass starts at the first reading) and decouple it (DO)."""
        w = _floats(wrench)
        if self.wrench_offset is not None:
            w = [wi - oi for wi, oi in zip(w, self.wrench_offset)]
        y, b = self.filtered, self._beta
        if y is not None and b < 1.0:
            w = [yi + b * (wi - yi) for yi, wi in zip(y, w)]
        self.filtered = tuple(w)
        return decouple(pose, self.filtered, self.config)

    def step(self, pose, wrench, action=None, decoupled: Decoupled | None = None) -> np.ndarray:
        """One control period: TCP pose (6), sensor wrench (6), revision factors (6) -> TCP increment (6).

        `decoupled` may pass `read(pose, wrench)` when the caller read this reading already (the
        filter must see every reading once).
        """
        cfg = self.config
        pose = _floats(pose)
        dec = decoupled if decoupled is not None else self.read(pose, wrench)
        if action is None:
            k = self._k
        else:
            a, g = _floats(action), self._k
            k = (
                (1.0 + min(max(a[0], -1.0), 1.0)) * g[0],
                (1.0 + min(max(a[1], -1.0), 1.0)) * g[1],
                (1.0 + min(max(a[2], -1.0), 1.0)) * g[2],
                (1.0 + min(max(a[3], -1.0), 1.0)) * g[3],
                (1.0 + min(max(a[4], -1.0), 1.0)) * g[4],
                (1.0 + min(max(a[5], -1.0), 1.0)) * g[5],
            )
        f, r = dec.f_dec, self.f_ref
        dp = (
            k[0] * (f[0] - r[0]),
            k[1] * (f[1] - r[1]),
            k[2] * (f[2] - r[2]),
            k[3] * (f[3] - r[3]),
            k[4] * (f[4] - r[4]),
            k[5] * (f[5] - r[5]),
        )
        dr = decouple_state(dp, dec, pose, cfg)
        feed = self._feed
        if cfg.stop_at_depth:  # never command the depth estimate past L
            feed = max(feed, dec.depth_m - cfg.depth_m)
        lim = self._lim
        out = np.array(
            [
                min(max(dr[0], -lim[0]), lim[0]),
                min(max(dr[1], -lim[1]), lim[1]),
                min(max(dr[2] + feed, -lim[2]), lim[2]),
                min(max(dr[3], -lim[3]), lim[3]),
                min(max(dr[4], -lim[4]), lim[4]),
                min(max(dr[5], -lim[5]), lim[5]),
            ]
        )
        self.last, self.last_gains_eff = dec, k
        return out
