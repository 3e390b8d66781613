"""The safety supervisor and the wrist sensor's tare (step 17): what keeps a gain schedule safe in a cell
that differs from the model it was searched on. numpy and the standard library only: this module ships
inside the bundle's `refit_runtime/` and runs there exactly as in the service's simulation.

    layer = SafetyLayer(controller_config, SafetyConfig(supervisor=SupervisorConfig.for_best_constant(0.35),
                                                        tare=TareConfig(samples=50)))
    layer.reset()                                    # before each insertion
    while layer.taring: layer.add_tare_reading(pose, wrench)          # N readings in free space, robot still
    mhcc.reset(); mhcc.wrench_offset = layer.tare_offset
    dr = supervised_step(mhcc, layer, pose, mhcc.read(pose, wrench), action)   # every control period

**The supervisor** (`Supervisor`) sits between the policy (a gain schedule, or any policy) and the
compliance law. Each control period it is given the controller's own low-passed, gravity-compensated
(and tared) wrist reading and the policy's gain scales s (K_eff = s o K, s = 1 + a), and returns scales
s' with

    min(floor_i, s_i) <= s'_i <= s_i      for every dimension i and every period,

that is, it can only lower a gain, never below the floor (where the schedule itself is below the floor,
it is left alone). It lowers them when it sees

- *chatter*: the RMS over a short window of the second difference of the force vector,
  ||F_k - 2 F_{k-1} + F_{k-2}||, a high-pass that is zero on a ramp (a contact building up) and four
  times the amplitude on the period-2 oscillation of a discrete compliance loop past its stability
  limit, stays above `chatter_threshold_n` for `persist_periods` periods in a row;
- optionally *growth*: that RMS has grown `growth_ratio` times over one window and is above
  `growth_min_n`;
- a *force ceiling*: |F| above `force_ceiling_n`;

and then caps every scale at the floor (latched for the insertion unless `recovery_periods` > 0).
A second, optional mode (`mode` "stiffness" or "both") is the paper's own idea run in the loop:
estimate the cell's contact stiffness at the first contact, as the slope of |F| against the commanded
approach along the hole axis, and rescale the gains as ETCL's law says (K ~ 1 / (k R L s): the gain
scales with the inverse of the plant's stiffness), divided by estimate / nominal where that ratio is
above 1 + `stiffness_margin`, again no lower than the floor.

**Why it cannot destabilise the loop.** The compliance law is dp = K_eff (F - F_ref): a passive,
memoryless admittance whose loop gain with the contact (K k_eff per period) sets its stability. The
supervisor's output is, at every period, a gain between the floor and the schedule's, and once it acts
it holds a constant gain at or below the floor's in the contact dimensions (the floor: a constant the
robust scan finds stable over the cell model; today the best constant, half the nominal stable limit).
A switch *down* from one stable constant gain to a lower stable constant gain of this law cannot create
an oscillation: the energy the admittance can inject per period falls with the gain, and the switch
happens once (latched) or with hysteresis (recovery after a quiet interval), never at the rate of the
sensor's noise. Lowering a gain only slows the correction (a longer insertion, more contact force in
the worst case, bounded by the floor's behaviour); it never raises the loop gain. The measured check is
docs/results/step17_supervisor*.json ("schedule + hair trigger"): a supervisor that acts at the second
period shows, in every cell, no failure and the floor constant's own peaks. What a switch does not
guarantee: that a chatter already excited dies out. The contact is an impact, and at 3x stiffness one
start of 24 kept bouncing at the best constant's gains after a late switch; a floor one scan step lower
(`FLOOR_STEP_BELOW_BEST`) ended it. The floor must be stable and absorbing over the cell model.

**The tare** (`Tare`): the runtime removes the wrist sensor's bias at the start of an insertion, as
integrators do: with the robot still, in free space, before any contact, it averages the first
`samples` gravity-compensated readings; that mean is the bias, subtracted from every later reading
(`MHCCController.wrench_offset`) before the low-pass. The caller guarantees free space and a still robot
for those periods (the runtime commands zero increments meanwhile); the bundle README says so.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any

import numpy as np

from app.control.controller import ControllerConfig, _floats, _rot, gravity_compensate

MODES = ("chatter", "stiffness", "both")
#: the floor one constant-scan step (sqrt 2) below the best constant: measured on A5 at 3x stiffness, a chatter
#: already excited at depth persists at the best constant's gains and dies out at this one
#: (docs/results/step17_supervisor*.json); `for_best_constant(scale, factor=FLOOR_STEP_BELOW_BEST)`
FLOOR_STEP_BELOW_BEST = 1.0 / math.sqrt(2.0)
REASONS = ("chatter", "growth", "force ceiling", "stiffness", "recovered")


class SupervisorError(ValueError):
    """A supervisor or tare configuration that cannot be used; `field` names the offending field."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field, self.reason = field, reason


def _check_fields(cls: type, d: Any, what: str) -> dict:
    """`d` as keyword arguments of `cls`: an object, no unknown key, each value of its default's type
    (a bool is not a number, an int is a float); refusals name the field as `what.field`."""
    if not isinstance(d, dict):
        raise SupervisorError(what, "must be an object")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise SupervisorError(f"{what}.{unknown[0]}", "unknown field")
    out = {}
    for key, value in d.items():
        f = known[key]
        default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
        name = f"{what}.{key}"
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise SupervisorError(name, f"must be true or false, got {value!r}")
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise SupervisorError(name, f"must be an integer, got {value!r}")
        elif isinstance(default, float) or (default is None and key.endswith(("_n", "_m", "_n_per_m"))):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise SupervisorError(name, f"must be a number, got {value!r}")
            value = None if value is None else float(value)
        elif isinstance(default, str):
            if not isinstance(value, str):
                raise SupervisorError(name, f"must be a string, got {value!r}")
        elif isinstance(default, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(default) or any(
                    isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
                raise SupervisorError(name, f"must be a list of {len(default)} numbers")
            value = tuple(float(v) for v in value)
        out[key] = value
    return out


def _finite(name: str, v: float, *, low: float | None = None, positive: bool = False) -> None:
    if not math.isfinite(v):
        raise SupervisorError(name, f"must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise SupervisorError(name, f"must be positive, got {v!r}")
    if low is not None and v < low:
        raise SupervisorError(name, f"must be at least {low:g}, got {v!r}")


@dataclass(frozen=True)
class SupervisorConfig:
    """The safety supervisor's parameters (module docstring); travels as the manifest's `supervisor` block."""

    #: on/off; off passes the policy's scales through untouched (`refit artefact run --no-supervisor`)
    enabled: bool = True
    #: "chatter" (chatter, growth and the force ceiling), "stiffness" (the first-contact stiffness
    #: estimate and ETCL's rescaling, plus the force ceiling) or "both"
    mode: str = "chatter"
    #: the scales (of the ETCL gains, x y z alpha beta gamma) the supervisor may lower to: a constant that
    #: is stable over the cell model (today the best constant's, `for_best_constant`; gamma at 1 as the
    #: schedule keeps it). Where the schedule's own scale is lower, it is kept
    floor_scales: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5, 0.5, 1.0)
    #: periods of the chatter RMS's window (of the force's second difference) [control periods]: short,
    #: because past the limit a contact's bounces grow about twofold a period (A5 at 3x stiffness)
    window_periods: int = 4
    #: chatter: the window's RMS of ||F_k - 2 F_{k-1} + F_{k-2}|| [N] above which a period counts
    #: (calibrate it on the nominal cell: `calibrate_threshold`; A5's is 1.49 N, 1.25x the largest of 32
    #: nominal starts of its searched schedule)
    chatter_threshold_n: float = 1.5
    #: chatter: consecutive periods above the threshold before the supervisor acts
    persist_periods: int = 1
    #: growth: act when the chatter RMS has grown this many times over one window (0: off)
    growth_ratio: float = 0.0
    #: growth: ... and is above this [N] (the RMS of a quiet contact is a few hundredths)
    growth_min_n: float = 0.3
    #: force ceiling on the filtered |F| [N] (the part's force rating; 0: off)
    force_ceiling_n: float = 10.0
    #: recovery: release the cap after this many consecutive quiet periods (chatter RMS below half the
    #: threshold, |F| below half the ceiling); 0 latches it for the insertion
    recovery_periods: int = 0
    #: stiffness mode: the filtered |F| [N] that marks the first contact
    contact_force_n: float = 1.0
    #: stiffness mode: periods after the first contact in which its peak |F| is sought
    stiffness_window_periods: int = 3
    #: stiffness mode: the first contact's peak |F| per metre of commanded approach since the last period in
    #: free space [N/m] in the nominal cell (measured in the nominal simulation on calibration starts,
    #: `calibrate_stiffness`); None: the mode cannot act
    nominal_stiffness_n_per_m: float | None = None
    #: stiffness mode: rescale only where estimate / nominal exceeds 1 + this (the estimate's spread
    #: over the nominal cell's starts)
    stiffness_margin: float = 0.3

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SupervisorError("supervisor.mode", f"must be one of {', '.join(MODES)}, got {self.mode!r}")
        floor = tuple(float(v) for v in self.floor_scales)
        object.__setattr__(self, "floor_scales", floor)
        if len(floor) != 6 or any(not (math.isfinite(v) and 0.0 < v <= 2.0) for v in floor):
            raise SupervisorError("supervisor.floor_scales", "six numbers in (0, 2] (scales of the ETCL gains)")
        for name in ("window_periods", "persist_periods", "stiffness_window_periods"):
            if getattr(self, name) < 1:
                raise SupervisorError(f"supervisor.{name}", f"must be at least 1, got {getattr(self, name)!r}")
        if self.window_periods > 1000 or self.stiffness_window_periods > 1000:
            raise SupervisorError("supervisor.window_periods", "at most 1000 periods")
        if self.recovery_periods < 0:
            raise SupervisorError("supervisor.recovery_periods", f"must be at least 0, got {self.recovery_periods!r}")
        _finite("supervisor.chatter_threshold_n", self.chatter_threshold_n, positive=True)
        _finite("supervisor.growth_ratio", self.growth_ratio, low=0.0)
        if 0.0 < self.growth_ratio <= 1.0:
            raise SupervisorError("supervisor.growth_ratio", "0 (off) or above 1")
        _finite("supervisor.growth_min_n", self.growth_min_n, low=0.0)
        _finite("supervisor.force_ceiling_n", self.force_ceiling_n, low=0.0)
        _finite("supervisor.contact_force_n", self.contact_force_n, positive=True)
        _finite("supervisor.stiffness_margin", self.stiffness_margin, low=0.0)
        if self.nominal_stiffness_n_per_m is not None:
            _finite("supervisor.nominal_stiffness_n_per_m", self.nominal_stiffness_n_per_m, positive=True)
        elif self.mode != "chatter":
            raise SupervisorError("supervisor.nominal_stiffness_n_per_m",
                                  f"mode {self.mode!r} needs the nominal cell's stiffness (calibrate_stiffness)")

    @classmethod
    def for_best_constant(cls, scale: float, factor: float = 1.0, **kw: Any) -> "SupervisorConfig":
        """A supervisor whose floor is `factor` times the constant scale `scale` of the ETCL gains (gamma at
        1); `factor=FLOOR_STEP_BELOW_BEST` is the floor that step 17's measurement found to stop an excited
        chatter at 3x stiffness."""
        return cls(floor_scales=(float(scale) * float(factor),) * 5 + (1.0,), **kw)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["floor_scales"] = list(self.floor_scales)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> "SupervisorConfig":
        """Read `to_dict`'s form (the manifest's block); refusals are SupervisorErrors naming the field."""
        return cls(**_check_fields(cls, d, "supervisor"))


@dataclass(frozen=True)
class TareConfig:
    """The wrist sensor's tare at the start of an insertion; travels as the manifest's `tare` block."""

    #: readings averaged for the bias, with the robot still in free space (at 100 Hz, 50 = 0.5 s);
    #: the caller guarantees free space for these periods. The offset's error is the noise / sqrt(samples)
    samples: int = 50
    #: on/off (off: no tare; the block documents what the bundle was evaluated with)
    enabled: bool = True
    #: tare the moments too; off: forces only. The compliance law integrates whatever constant error is
    #: left in a reading (dp = K F every period), and the tare's own error is the noise over sqrt(samples):
    #: a moment error of 0.0016 N m (0.005 N m noise, 10 samples) tilts A5's peg enough to cost 38 % of
    #: the best constant's return, where a force error of 0.03 N costs 6 % (step 17's measurement)
    moments: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.samples <= 10_000:
            raise SupervisorError("tare.samples", f"must be an integer in 1..10000, got {self.samples!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> "TareConfig":
        return cls(**_check_fields(cls, d, "tare"))


@dataclass(frozen=True)
class SafetyConfig:
    """What runs around the compliance law: the supervisor and the tare, each optional (None: absent,
    today's behaviour). Its dict is the manifest's `supervisor` and `tare` blocks."""

    #: the supervisor (None: none)
    supervisor: SupervisorConfig | None = None
    #: the tare (None: none)
    tare: TareConfig | None = None

    def to_dict(self) -> dict:
        out = {}
        if self.supervisor is not None:
            out["supervisor"] = self.supervisor.to_dict()
        if self.tare is not None:
            out["tare"] = self.tare.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: Any) -> "SafetyConfig":
        if not isinstance(d, dict):
            raise SupervisorError("safety", "must be an object")
        unknown = sorted(set(d) - {"supervisor", "tare"})
        if unknown:
            raise SupervisorError(unknown[0], "unknown field")
        sup, tare = d.get("supervisor"), d.get("tare")
        return cls(supervisor=None if sup is None else SupervisorConfig.from_dict(sup),
                   tare=None if tare is None else TareConfig.from_dict(tare))

    @property
    def active(self) -> bool:
        return self.supervisor is not None or self.tare is not None


@dataclass
class SupervisorEvent:
    """One thing the supervisor did in an insertion."""

    #: the control period (0: the first after the tare) and its time [s]
    step: int
    time_s: float
    #: one of REASONS
    reason: str
    #: the measure that triggered it (chatter RMS [N], |F| [N], stiffness estimate / nominal)
    value: float
    #: the schedule's scales this period and what the supervisor passed on
    scales_before: list[float] = field(default_factory=list)
    scales_after: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


class Supervisor:
    """The safety supervisor (module docstring): `step(wrench, scales, approach_m)` -> scales, only lower."""

    def __init__(self, config: SupervisorConfig, control_period_s: float = 0.01):
        self.config = config
        self.period = float(control_period_s)
        self._floor = tuple(config.floor_scales)
        self.reset()

    def reset(self) -> None:
        """A new insertion: forget the history, the latch, the stiffness estimate and the events."""
        self.events: list[SupervisorEvent] = []
        self.steps = 0
        self.capped = False
        self._f1: tuple | None = None  # F one and two periods back
        self._f2: tuple | None = None
        self._d2 = deque(maxlen=self.config.window_periods)  # ||second difference||^2 of the window
        self._rms_history = deque(maxlen=self.config.window_periods + 1)
        self._above = 0
        self._quiet = 0
        self.chatter_rms_n = 0.0
        self.peak_chatter_rms_n = 0.0
        #: stiffness mode: the approach at the last period in free space, the first contact's periods so
        #: far and its peak (approach, |F|), the estimate [N/m] and the factor (<= 1)
        self._free_approach = 0.0
        self._contact_periods = 0
        self._contact_peak = (0.0, 0.0)
        self.stiffness_n_per_m: float | None = None
        self.stiffness_factor = 1.0

    # -- detection ---------------------------------------------------------------------------------
    def _chatter(self, f: tuple) -> float:
        f1, f2 = self._f1, self._f2
        if f1 is not None and f2 is not None:
            d = (f[0] - 2.0 * f1[0] + f2[0], f[1] - 2.0 * f1[1] + f2[1], f[2] - 2.0 * f1[2] + f2[2])
            self._d2.append(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        self._f2, self._f1 = f1, f
        if not self._d2:
            return 0.0
        return math.sqrt(sum(self._d2) / len(self._d2))

    def _stiffness(self, force: float, approach_m: float | None) -> float | None:
        """The first contact's stiffness, once its window is over: its peak |F| over the commanded approach
        from the last period in free space (|F| below half the contact force) to the peak.

        Why the peak and not a regression: in this simulation (and a chamfered real part) the first contact
        is an impact of 1-3 periods, after which the compliance has already moved the peg off; within it,
        the force the same approach builds scales with the contact's stiffness (through the filter)."""
        cfg = self.config
        if approach_m is None or self.stiffness_n_per_m is not None:
            return None
        if self._contact_periods == 0:
            if force < 0.5 * cfg.contact_force_n:
                self._free_approach = float(approach_m)
            if force < cfg.contact_force_n:
                return None
        self._contact_periods += 1
        if force > self._contact_peak[1]:
            self._contact_peak = (float(approach_m), force)
        if self._contact_periods < cfg.stiffness_window_periods:
            return None
        travel = self._contact_peak[0] - self._free_approach
        self.stiffness_n_per_m = self._contact_peak[1] / max(travel, 1e-6)  # 1 um: a wall at once
        return self.stiffness_n_per_m

    def _event(self, reason: str, value: float, before: list, after: list) -> None:
        self.events.append(SupervisorEvent(self.steps, self.steps * self.period, reason, float(value),
                                           [float(v) for v in before], [float(v) for v in after]))

    # -- the step ------------------------------------------------------------------------------------
    def step(self, wrench, scales, approach_m: float | None = None) -> list[float]:
        """Scales (6) for this period, from the controller's filtered, gravity-compensated wrench (6) and
        the policy's scales (6); `approach_m`: the commanded approach along -Z of the hole since the
        insertion began (the stiffness mode's abscissa). Returns `scales` itself (the same object) when it
        changes nothing, else a new list with min(floor, s) <= s' <= s per dimension."""
        cfg = self.config
        if not cfg.enabled:
            return scales
        w = _floats(wrench)
        f = (w[0], w[1], w[2])
        force = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        s = _floats(scales)
        rms = self._chatter(f)
        self.chatter_rms_n = rms
        self.peak_chatter_rms_n = max(self.peak_chatter_rms_n, rms)
        self._rms_history.append(rms)
        floor = self._floor
        lowest = [min(fl, si) for fl, si in zip(floor, s)]
        watch_chatter = cfg.mode in ("chatter", "both")
        reason, value = None, 0.0
        if not self.capped:
            if cfg.force_ceiling_n > 0 and force > cfg.force_ceiling_n:
                reason, value = "force ceiling", force
            elif watch_chatter:
                self._above = self._above + 1 if rms > cfg.chatter_threshold_n else 0
                old = self._rms_history[0] if len(self._rms_history) > cfg.window_periods else None
                if self._above >= cfg.persist_periods:
                    reason, value = "chatter", rms
                elif (cfg.growth_ratio > 0 and old is not None and rms > cfg.growth_min_n
                      and rms > cfg.growth_ratio * max(old, 1e-9)):
                    reason, value = "growth", rms / max(old, 1e-9)
            if reason is not None:
                self.capped, self._quiet = True, 0
        elif cfg.recovery_periods > 0:
            quiet = rms < 0.5 * cfg.chatter_threshold_n and (cfg.force_ceiling_n <= 0 or force < 0.5 * cfg.force_ceiling_n)
            self._quiet = self._quiet + 1 if quiet else 0
            if self._quiet >= cfg.recovery_periods:
                self.capped, self._above = False, 0
                self._event("recovered", rms, lowest, s)
        if cfg.mode in ("stiffness", "both") and cfg.nominal_stiffness_n_per_m:
            slope = self._stiffness(force, approach_m)
            if slope is not None:
                ratio = slope / cfg.nominal_stiffness_n_per_m
                if ratio > 1.0 + cfg.stiffness_margin:
                    self.stiffness_factor = 1.0 / ratio  # ETCL: the gain as the inverse of the plant's stiffness
                    after = [max(si * self.stiffness_factor, lo) for si, lo in zip(s, lowest)]
                    self._event("stiffness", ratio, s, after)
        if self.capped:
            out = lowest
        elif self.stiffness_factor < 1.0:
            k = self.stiffness_factor
            out = [max(si * k, lo) for si, lo in zip(s, lowest)]
        else:
            out = None
        if reason is not None:
            self._event(reason, value, s, out)
        self.steps += 1
        if out is None or out == s:
            return scales
        # the contract, enforced whatever the branches above did: never above the schedule, never below
        # min(floor, schedule)
        return [min(max(o, lo), si) for o, lo, si in zip(out, lowest, s)]

    def report(self) -> dict:
        """What the supervisor did in this insertion (JSON-ready)."""
        return {"enabled": self.config.enabled, "mode": self.config.mode, "steps": self.steps,
                "capped": self.capped, "fired": bool(self.events), "events": [e.to_dict() for e in self.events],
                "peak_chatter_rms_n": self.peak_chatter_rms_n, "stiffness_n_per_m": self.stiffness_n_per_m,
                "stiffness_factor": self.stiffness_factor}


class Tare:
    """The bias of the wrist sensor: the mean of the first `samples` gravity-compensated readings."""

    def __init__(self, config: TareConfig, controller: ControllerConfig):
        self.config, self.controller = config, controller
        self.reset()

    def reset(self) -> None:
        self._sum = [0.0] * 6
        self.count = 0
        self.offset: tuple | None = None

    @property
    def done(self) -> bool:
        return (not self.config.enabled) or self.count >= self.config.samples

    def add(self, pose, wrench) -> bool:
        """One reading (robot still, free space); True once the offset is known."""
        if self.done:
            return True
        p = _floats(pose)
        comp = gravity_compensate(wrench, _rot(p[3:6]), self.controller)
        self._sum = [a + float(b) for a, b in zip(self._sum, comp)]
        self.count += 1
        if self.count >= self.config.samples:
            mean = [v / self.count for v in self._sum]
            self.offset = tuple(mean if self.config.moments else mean[:3] + [0.0, 0.0, 0.0])
        return self.done


class SafetyLayer:
    """The supervisor and the tare of one controller, used identically by the env (the service's
    evaluation) and the bundle's runtime: `reset`, `add_tare_reading` while `taring`, then
    `supervised_step` every period."""

    def __init__(self, controller: ControllerConfig, config: SafetyConfig, supervisor_enabled: bool = True):
        self.config = config
        self.controller = controller
        self.supervisor = Supervisor(config.supervisor, controller.control_period_s) if config.supervisor else None
        self.supervisor_enabled = bool(supervisor_enabled)
        self.tare = Tare(config.tare, controller) if config.tare and config.tare.enabled else None
        self.reset()

    def reset(self) -> None:
        """A new insertion: a new tare, a fresh supervisor, the approach counted from zero."""
        self.approach_m = 0.0
        if self.supervisor is not None:
            self.supervisor.reset()
        if self.tare is not None:
            self.tare.reset()

    @property
    def taring(self) -> bool:
        """Whether the tare still needs readings (the robot must stay still in free space meanwhile)."""
        return self.tare is not None and not self.tare.done

    def add_tare_reading(self, pose, wrench) -> None:
        self.tare.add(pose, wrench)

    @property
    def tare_offset(self) -> tuple | None:
        """The bias removed from every reading after the tare (sensor frame, N and N m), or None."""
        return None if self.tare is None else self.tare.offset

    def revise(self, action, wrench_comp):
        """The policy's revision factors a -> the supervisor's (a' = s' - 1 with s = 1 + clip(a)); the same
        object when nothing changes, so that an idle supervisor leaves the step bit-identical."""
        sup = self.supervisor
        if sup is None or not self.supervisor_enabled or action is None:
            return action
        a = _floats(action)
        scales = [1.0 + min(max(float(v), -1.0), 1.0) for v in a]
        out = sup.step(wrench_comp, scales, self.approach_m)
        if out is scales:
            return action
        return [v - 1.0 for v in out]

    def record_increment(self, increment) -> None:
        """The commanded approach along -Z of the hole (the stiffness estimate's abscissa)."""
        self.approach_m -= float(increment[2])

    def report(self) -> dict:
        """What this insertion's tare and supervisor did (JSON-ready)."""
        out: dict = {"tare_offset": None if self.tare_offset is None else list(self.tare_offset),
                     "tare_samples": 0 if self.tare is None else self.tare.count}
        out["supervisor"] = None if self.supervisor is None else {**self.supervisor.report(),
                                                                  "enabled": self.supervisor_enabled and self.supervisor.config.enabled}
        return out


def supervised_step(mhcc, layer: SafetyLayer | None, pose, decoupled, action) -> np.ndarray:
    """One control period of `MHCCController` with the safety layer: the supervisor revises the policy's
    action from the controller's filtered reading, the compliance law runs, the increment is recorded.
    The env and the runtime both call this, so their increments are the same numbers."""
    if layer is not None:
        action = layer.revise(action, decoupled.wrench_comp)
    dr = mhcc.step(pose, None, action, decoupled=decoupled)
    if layer is not None:
        layer.record_increment(dr)
    return dr


def calibrate_threshold(peaks: list[float], margin: float = 1.25) -> float:
    """A chatter threshold from the nominal cell: `margin` times the largest peak chatter RMS over calibration
    starts of the schedule alone (so that it fires on none of them: the nominal cell keeps its value)."""
    finite = [float(v) for v in peaks if v is not None and math.isfinite(v)]
    if not finite:
        raise SupervisorError("chatter_threshold_n", "no calibration start")
    return margin * max(finite)


def calibrate_stiffness(estimates: list[float]) -> float:
    """The nominal cell's stiffness for `nominal_stiffness_n_per_m`: the median of the first-contact
    estimates over calibration starts (the median: a start that grazes the chamfer reads low)."""
    finite = sorted(v for v in estimates if v is not None and math.isfinite(v) and v > 0)
    if not finite:
        raise SupervisorError("nominal_stiffness_n_per_m", "no calibration start reached a contact")
    n = len(finite)
    return finite[n // 2] if n % 2 else 0.5 * (finite[n // 2 - 1] + finite[n // 2])
