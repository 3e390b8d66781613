"""The cell model (step 17): the true cell differs from the declared model, within ranges a job designs for.

A job declares a model of its cell: the object (geometry, clearance, the material's foundation modulus
and friction) and the environment (`EnvConfig`: the sensor's noise, the start errors, the robot's servo
stiffness). The controller's gains come from that declared model (ETCL of the declared geometry, the
schedule searched on it). A real cell is not the declared model: its contact is stiffer or softer, its
friction and clearance differ, its sensor is noisier and keeps a bias after taring, its robot is softer.

- `CellRanges`: how far each quantity of the true cell may be from the declared one (the ranges a job
  designs for; docs/method.md, "Step 17: the cell model", gives each range's source).
- `CellScenario`: one named point of the cell: the factors of the declared quantities and the absolute
  values of the sensor's noise and bias.
- `scenario_grid(ranges, joint_draws, seed)`: the named scenarios, fixed before any run: nominal, each
  quantity alone at the extremes of its range, and seeded joint draws of all of them together.
- `apply_scenario(assembly, env_config, scenario)`: what the SIMULATION uses in that cell (a
  `CellSimulation`: the true object, the true environment, and the declared gains, unchanged).

The controller never sees the scenario: its gains and its schedule stay the declared model's, and only the
plant (the MuJoCo scene and the sensor) changes. Every scenario's scene steps with zero MuJoCo warnings at
the default 1 ms timestep (tests/sim/test_cell.py runs the extremes).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.control.etcl import Gains
from app.control.geometry import Assembly, GeometryError, load_assembly_object, parse_assembly_object
from app.sim.env import EnvConfig


class CellRangeError(ValueError):
    """A cell range or scenario that cannot be used; `field` names the offending part (the API's 422)."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field, self.reason = field, reason


#: moments follow forces in proportion: the default sensor's moment noise per newton of force noise
#: (0.005 N m per 0.1 N, `EnvConfig`), i.e. a lever of 5 cm
MOMENT_PER_FORCE_M = 0.05
#: the largest factors the ranges accept, each with its reason: a contact more than 10x stiffer than the
#: declared one needs a physics timestep below 1 ms (docs/method.md "Step 8", contact_probes.json); a
#: friction factor past 10 leaves every declared coefficient's neighbourhood; past 3x the start error
#: leaves the chamfer (0.9 mm x 3 against 1 mm + the clearance)
MAX_FACTOR = {"contact_stiffness": 10.0, "friction": 10.0, "clearance": 10.0, "start_error": 3.0,
              "servo_stiffness": 10.0}
#: the largest sensor figures accepted [N]: five times the force of a contact the parts survive (10 N
#: rating) is no sensor a force loop can use
MAX_FORCE_NOISE_N = 5.0
MAX_FORCE_BIAS_N = 5.0
MAX_LATENCY_PERIODS = 10


def _pair(d: dict, name: str) -> tuple[float, float]:
    v = d[name]
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise CellRangeError(name, "must be [low, high], two numbers")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise CellRangeError(name, "must be [low, high], two numbers")
    return float(v[0]), float(v[1])


@dataclass(frozen=True)
class CellRanges:
    """The ranges of the true cell a job designs for, around the declared model (docs/method.md, "Step 17:
    the cell model", gives each one's source). Factors multiply the declared value; the nominal (1, or the
    declared sensor) must lie inside every range."""

    contact_stiffness: tuple[float, float] = (0.5, 3.0)
    """Factor of the declared foundation modulus k [N/m^3] (the contact's stiffness per area and
    interference): machined parts' contact is stiffer than the declared default (penetration 3.9x the
    clearance at 10 N, docs/method.md "Step 8"), and few users know k within x2."""
    friction: tuple[float, float] = (0.5, 2.0)
    """Factor of the declared Coulomb coefficient mu (Factory/FORGE randomise the fixed part's friction
    over 0.25-1.25, x0.5-x2.5 of 0.5)."""
    clearance: tuple[float, float] = (0.5, 1.5)
    """Factor of the declared radial clearance c (machining tolerance of a fit: +-50 %)."""
    force_noise_n: tuple[float, float] = (0.1, 0.3)
    """Standard deviation of the wrist sensor's force noise per reading [N], absolute (the Robotiq FT 300-S
    specifies 0.1 N at 100 Hz; a cell's cabling, vibration and a worn sensor triple it). Moments in
    proportion (`MOMENT_PER_FORCE_M`)."""
    force_bias_n: float = 0.3
    """Largest constant force bias per axis left after taring [N] (3x the FT 300's noise: drift between
    tares, a tare taken in another pose); a scenario's bias lies in [-this, +this] per axis."""
    moment_bias_nm: float = 0.3 * MOMENT_PER_FORCE_M
    """Largest constant moment bias per axis left after taring [N m] (the force bias's, in proportion)."""
    start_error: tuple[float, float] = (1.0, 1.5)
    """Factor of the declared start errors (lateral, tilt and yaw of `EnvConfig.initial_*`): a cell's part
    feeder and gripper place worse than declared (IndustReal, Factory randomise the start pose)."""
    servo_stiffness: tuple[float, float] = (0.3, 1.0)
    """Factor of the robot's servo stiffness at the TCP (`SceneConfig.robot_stiffness_*`; its damping
    follows at the same ratio): a serial arm in an extended pose is softer than declared, never stiffer
    (Factory/FORGE randomise the controller gains, noise level 0.41)."""
    control_latency_periods: tuple[int, int] = (0, 0)
    """Whole control periods between a reading and the execution of its increment (`EnvConfig.
    control_latency_periods`): a robot's command interface adds a period or more (10 ms at 100 Hz). Off by
    default: a robot's latency is a property its vendor states, to be declared in the environment (the
    search then sees it) rather than designed for as an unknown; it matters: one period halves A5's stable
    constant scale (x0.177 inserts with return -55, x0.25 and the best constant x0.354 chatter, -416 and
    -871; docs/results/step17_A5_latency_scan.json). (0, 1) adds it to the grid."""

    def __post_init__(self) -> None:
        for name, top in MAX_FACTOR.items():
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise CellRangeError(name, "must be finite numbers")
            if not 0.0 < lo <= 1.0 <= hi:
                raise CellRangeError(name, f"need 0 < low <= 1 <= high (the declared cell inside), got [{lo:g}, {hi:g}]")
            if hi > top:
                raise CellRangeError(name, f"high {hi:g} is past {top:g} (docs/method.md, 'Step 17: the cell model')")
        lo, hi = self.force_noise_n
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi <= MAX_FORCE_NOISE_N):
            raise CellRangeError("force_noise_n", f"need 0 <= low <= high <= {MAX_FORCE_NOISE_N:g} N, got [{lo:g}, {hi:g}]")
        for name, top in (("force_bias_n", MAX_FORCE_BIAS_N), ("moment_bias_nm", MAX_FORCE_BIAS_N * MOMENT_PER_FORCE_M)):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= top):
                raise CellRangeError(name, f"need 0 <= value <= {top:g}, got {v:g}")
        lo, hi = self.control_latency_periods
        if any(isinstance(x, bool) or x != int(x) for x in (lo, hi)) or not 0 <= lo <= hi <= MAX_LATENCY_PERIODS:
            raise CellRangeError("control_latency_periods",
                                 f"need whole periods 0 <= low <= high <= {MAX_LATENCY_PERIODS}, got [{lo}, {hi}]")
        if lo != 0:
            raise CellRangeError("control_latency_periods", "low must be 0 (the declared loop, no latency)")

    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Any) -> "CellRanges":
        """Read `to_dict`'s form (any subset of the fields: the others keep their defaults); every problem
        is a CellRangeError naming the field."""
        if not isinstance(d, dict):
            raise CellRangeError("cell_ranges", "must be an object")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CellRangeError(unknown[0], "unknown field")
        kw: dict[str, Any] = {}
        for name in d:
            if name in ("force_bias_n", "moment_bias_nm"):
                v = d[name]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise CellRangeError(name, "must be a number")
                kw[name] = float(v)
            elif name == "control_latency_periods":
                lo, hi = _pair(d, name)
                if lo != int(lo) or hi != int(hi):
                    raise CellRangeError(name, "must be whole periods")
                kw[name] = (int(lo), int(hi))
            else:
                kw[name] = _pair(d, name)
        return cls(**kw)


@dataclass(frozen=True)
class CellScenario:
    """One named point of the cell: what the true cell is, relative to the declared model."""

    name: str
    """A name that says what changed (`contact_stiffness_x3`, `force_noise_0.3N`, `joint_2`, `nominal`)."""
    contact_stiffness: float = 1.0
    """Factor of the declared foundation modulus."""
    friction: float = 1.0
    """Factor of the declared friction coefficient."""
    clearance: float = 1.0
    """Factor of the declared clearance."""
    force_noise_n: float | None = None
    """The sensor's force noise [N], absolute; None: the declared environment's. Moments in proportion
    to the declared moment noise."""
    force_bias_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant force bias of the wrist reading left after taring, sensor frame [N]
    (`EnvConfig.residual_force_bias_n`: on from the episode's first reading, unseen by a tare)."""
    moment_bias_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Constant moment bias of the wrist reading left after taring, sensor frame [N m]
    (`EnvConfig.residual_moment_bias_nm`)."""
    start_error: float = 1.0
    """Factor of the declared start errors (lateral, tilt, yaw)."""
    servo_stiffness: float = 1.0
    """Factor of the robot's servo stiffness (translation and rotation)."""
    control_latency_periods: int = 0
    """Control periods the increment is held back (0: the declared loop)."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise CellRangeError("name", "a non-empty string")
        for name in ("contact_stiffness", "friction", "clearance", "start_error", "servo_stiffness"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise CellRangeError(name, f"must be a positive factor, got {v!r}")
        if self.force_noise_n is not None and not (math.isfinite(self.force_noise_n) and self.force_noise_n >= 0):
            raise CellRangeError("force_noise_n", f"must be >= 0 or null, got {self.force_noise_n!r}")
        for name in ("force_bias_n", "moment_bias_nm"):
            v = getattr(self, name)
            if len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
                raise CellRangeError(name, "three finite numbers (x, y, z, sensor frame)")
        if isinstance(self.control_latency_periods, bool) or not isinstance(self.control_latency_periods, int) \
                or not 0 <= self.control_latency_periods <= MAX_LATENCY_PERIODS:
            raise CellRangeError("control_latency_periods", f"an integer, 0 to {MAX_LATENCY_PERIODS}")

    @property
    def is_nominal(self) -> bool:
        return self == CellScenario(self.name)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["force_bias_n"], d["moment_bias_nm"] = list(self.force_bias_n), list(self.moment_bias_nm)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> "CellScenario":
        if not isinstance(d, dict):
            raise CellRangeError("scenario", "must be an object")
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise CellRangeError(unknown[0], "unknown field")
        d = dict(d)
        for name in ("force_bias_n", "moment_bias_nm"):
            if name in d:
                if not isinstance(d[name], (list, tuple)):
                    raise CellRangeError(name, "three numbers")
                d[name] = tuple(float(x) for x in d[name])
        try:
            return cls(**d)
        except TypeError as exc:
            raise CellRangeError("scenario", str(exc)) from None

    def describe(self, assembly: Any, env_config: EnvConfig | None = None) -> dict:
        """The scenario's factors and the absolute values of the true cell they give for this declared model."""
        sim = apply_scenario(assembly, env_config, self)
        a, c = sim.assembly, sim.env_config
        return {**self.to_dict(), "absolute": {
            "foundation_modulus_n_per_m3": a.k, "friction": a.mu, "clearance_mm": a.spec.clearance_mm,
            "force_noise_n": c.force_noise_n, "moment_noise_nm": c.moment_noise_nm,
            "residual_force_bias_n": list(c.residual_force_bias_n),
            "residual_moment_bias_nm": list(c.residual_moment_bias_nm),
            "initial_lateral_mm": c.initial_lateral_mm, "initial_tilt_deg": c.initial_tilt_deg,
            "initial_yaw_deg": c.initial_yaw_deg, "robot_stiffness_n_per_m": c.scene.robot_stiffness_n_per_m,
            "robot_stiffness_nm_per_rad": c.scene.robot_stiffness_nm_per_rad,
            "control_latency_periods": c.control_latency_periods, "timestep_s": c.scene.timestep_s}}


def _g(v: float) -> str:
    return f"{v:.3g}"


def extremes(ranges: CellRanges) -> list[CellScenario]:
    """Each quantity alone at the ends of its range, skipping an end that is the declared cell (a factor of
    1, no latency) or the default sensor's noise (`EnvConfig().force_noise_n`: the nominal's)."""
    out: list[CellScenario] = []
    for name in ("contact_stiffness", "friction", "clearance", "start_error", "servo_stiffness"):
        for v in getattr(ranges, name):
            if v != 1.0:
                out.append(CellScenario(f"{name}_x{_g(v)}", **{name: v}))
    for v in ranges.force_noise_n:
        if v != EnvConfig().force_noise_n:
            out.append(CellScenario(f"force_noise_{_g(v)}N", force_noise_n=v))
    b, m = ranges.force_bias_n, ranges.moment_bias_nm
    if b > 0:
        # axial both ways (a bias along the feed reads as contact, or as a pull), lateral one way (the
        # section's symmetry makes +x and -x alike to within its shape)
        out.append(CellScenario(f"force_bias_z+{_g(b)}N", force_bias_n=(0.0, 0.0, b)))
        out.append(CellScenario(f"force_bias_z-{_g(b)}N", force_bias_n=(0.0, 0.0, -b)))
        out.append(CellScenario(f"force_bias_x+{_g(b)}N", force_bias_n=(b, 0.0, 0.0)))
    if m > 0:
        out.append(CellScenario(f"moment_bias_x+{_g(m)}Nm", moment_bias_nm=(m, 0.0, 0.0)))
    hi = ranges.control_latency_periods[1]
    if hi > 0:
        out.append(CellScenario(f"latency_{hi}", control_latency_periods=hi))
    return out


def joint_draw(ranges: CellRanges, rng: np.random.Generator, name: str) -> CellScenario:
    """Every quantity drawn at once: factors log-uniform over their range (a factor's x0.5 and x2 are
    equally far), the noise uniform, each bias axis uniform in [-max, +max], the latency uniform."""

    def log_uniform(lo: float, hi: float) -> float:
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi)))) if hi > lo else float(lo)

    factors = {n: log_uniform(*getattr(ranges, n))
               for n in ("contact_stiffness", "friction", "clearance", "start_error", "servo_stiffness")}
    noise = float(rng.uniform(*ranges.force_noise_n))
    bias = tuple(float(x) for x in rng.uniform(-ranges.force_bias_n, ranges.force_bias_n, 3))
    moment = tuple(float(x) for x in rng.uniform(-ranges.moment_bias_nm, ranges.moment_bias_nm, 3))
    lo, hi = ranges.control_latency_periods
    latency = int(rng.integers(lo, hi + 1))
    return CellScenario(name, **factors, force_noise_n=noise, force_bias_n=bias, moment_bias_nm=moment,  # type: ignore[arg-type]
                        control_latency_periods=latency)


def scenario_grid(ranges: CellRanges = CellRanges(), joint_draws: int = 4, seed: int = 0) -> list[CellScenario]:
    """The named scenarios of a robust evaluation, fixed before any run: `nominal` (the declared cell), each
    quantity alone at its extremes (`extremes`), and `joint_draws` seeded draws of all quantities together
    (`joint_1` ...). The same arguments give the same list, in the same order."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x17CE11]))
    return [CellScenario("nominal"), *extremes(ranges),
            *(joint_draw(ranges, rng, f"joint_{i + 1}") for i in range(int(joint_draws)))]


#: quantities a scenario may be named by in `scenario_from_spec` ("name=value"), with the field each sets
_SPEC_FIELDS = {"contact_stiffness": "contact_stiffness", "friction": "friction", "clearance": "clearance",
                "start_error": "start_error", "servo_stiffness": "servo_stiffness", "force_noise_n": "force_noise_n",
                "latency": "control_latency_periods", "force_bias_x": 0, "force_bias_y": 1, "force_bias_z": 2,
                "moment_bias_x": 3, "moment_bias_y": 4, "moment_bias_z": 5}


def scenario_from_spec(spec: str) -> CellScenario:
    """One quantity changed alone, from text: `nominal`, `contact_stiffness=3`, `force_noise_n=0.25`,
    `force_bias_z=0.3`, `latency=1`, ... (a command line's `--scenario`); the name says what changed."""
    spec = spec.strip()
    if spec == "nominal":
        return CellScenario("nominal")
    name, sep, value = spec.partition("=")
    name = name.strip()
    if not sep or name not in _SPEC_FIELDS:
        raise CellRangeError("scenario", f"{spec!r}: 'nominal' or NAME=VALUE, NAME one of {', '.join(_SPEC_FIELDS)}")
    try:
        v = float(value)
    except ValueError:
        raise CellRangeError(name, f"{value!r} is not a number") from None
    target = _SPEC_FIELDS[name]
    if isinstance(target, int):
        vec = [0.0] * 3
        vec[target % 3] = v
        key = "force_bias_n" if target < 3 else "moment_bias_nm"
        unit = "N" if target < 3 else "Nm"
        return CellScenario(f"{name}{v:+.3g}{unit}", **{key: tuple(vec)})  # type: ignore[arg-type]
    if target == "control_latency_periods":
        if v != int(v):
            raise CellRangeError(name, "whole periods")
        return CellScenario(f"latency_{int(v)}", control_latency_periods=int(v))
    if target == "force_noise_n":
        return CellScenario(f"force_noise_{_g(v)}N", force_noise_n=v)
    return CellScenario(f"{name}_x{_g(v)}", **{target: v})


@dataclass(frozen=True)
class CellSimulation:
    """What the simulation of one scenario uses: the true cell, with the controller's declared gains."""

    scenario: CellScenario
    """The scenario this is."""
    assembly: Assembly
    """The true object: the declared geometry with the scenario's foundation modulus, friction, clearance."""
    env_config: EnvConfig
    """The true environment: the scenario's sensor noise and bias, start errors, servo stiffness, latency."""
    gains: Gains
    """The controller's gains: the declared model's (ETCL of the declared object), never the true cell's."""
    declared: Assembly = field(repr=False)
    """The declared object (what the controller was designed for)."""

    def env_spec(self) -> dict:
        """{"assembly", "gains", "config"}: the JSON form `app.learning.schedule_episodes.run_episodes` and
        `cached_env` take (also what a cluster worker is sent)."""
        return {"assembly": self.assembly.to_dict(), "gains": self.gains.as_dict(), "config": self.env_config.to_dict()}

    def make_env(self):
        """The `PegInHoleEnv` of this cell (the true plant, the declared gains)."""
        from app.sim.env import PegInHoleEnv

        return PegInHoleEnv(self.assembly, self.gains, self.env_config)


def declared_gains(assembly: Any) -> Gains:
    """The controller's gains for the declared object (the env's default: ETCL from the group's cuboid)."""
    from app.sim.env import default_gains

    return default_gains(load_assembly_object(assembly))


def apply_scenario(assembly: Any, env_config: EnvConfig | dict | None, scenario: CellScenario,
                   gains: Gains | dict | None = None) -> CellSimulation:
    """The true cell of `scenario` for the declared object `assembly` and environment `env_config`:
    the material's foundation modulus and friction and the clearance scaled, the sensor's noise set (moments
    in proportion) and its bias added, the start errors scaled, the servo stiffness scaled, the latency set.
    The controller's gains stay the declared model's: `gains` when given (a schedule's base gains, a bundle's
    manifest), else ETCL of the declared object (`declared_gains`), never recomputed for the true cell.
    The nominal scenario returns the declared object and environment unchanged (the same dicts, so the
    same cached envs and the same numbers). Raises CellRangeError naming the field when the true cell is
    not a valid object (a friction past 2, a clearance that no longer fits)."""
    declared = load_assembly_object(assembly)
    cfg = env_config if isinstance(env_config, EnvConfig) else (EnvConfig.from_dict(env_config) if env_config else EnvConfig())
    base = declared_gains(declared) if gains is None else (gains if isinstance(gains, Gains) else Gains.from_dict(gains))
    s = scenario
    true_asm = declared
    if (s.contact_stiffness, s.friction, s.clearance) != (1.0, 1.0, 1.0):
        d = declared.to_dict()
        d["material"]["foundation_modulus_n_per_m3"] = declared.k * s.contact_stiffness
        d["material"]["friction"] = declared.mu * s.friction
        d["clearance_mm"] = declared.spec.clearance_mm * s.clearance
        try:
            true_asm = parse_assembly_object(d)
        except GeometryError as exc:
            field_of = {"material.foundation_modulus_n_per_m3": "contact_stiffness", "material.friction": "friction",
                        "clearance_mm": "clearance"}
            e = exc.errors[0]
            raise CellRangeError(field_of.get(e.field, e.field), f"the true cell is not a valid object: {e}") from None
    changes: dict[str, Any] = {}
    if s.force_noise_n is not None and s.force_noise_n != cfg.force_noise_n:
        ratio = cfg.moment_noise_nm / cfg.force_noise_n if cfg.force_noise_n > 0 else MOMENT_PER_FORCE_M
        changes.update(force_noise_n=float(s.force_noise_n), moment_noise_nm=float(s.force_noise_n) * ratio)
    if any(s.force_bias_n) or any(s.moment_bias_nm):  # left after taring: a tare in `reset` does not see it
        changes.update(
            residual_force_bias_n=tuple(a + b for a, b in zip(cfg.residual_force_bias_n, s.force_bias_n)),
            residual_moment_bias_nm=tuple(a + b for a, b in zip(cfg.residual_moment_bias_nm, s.moment_bias_nm)))
    if s.start_error != 1.0:
        changes.update(initial_lateral_mm=cfg.initial_lateral_mm * s.start_error,
                       initial_tilt_deg=cfg.initial_tilt_deg * s.start_error,
                       initial_yaw_deg=cfg.initial_yaw_deg * s.start_error)
    if s.servo_stiffness != 1.0:
        changes["scene"] = dataclasses.replace(
            cfg.scene, robot_stiffness_n_per_m=cfg.scene.robot_stiffness_n_per_m * s.servo_stiffness,
            robot_stiffness_nm_per_rad=cfg.scene.robot_stiffness_nm_per_rad * s.servo_stiffness)
    if s.control_latency_periods:
        changes["control_latency_periods"] = cfg.control_latency_periods + s.control_latency_periods
    true_cfg = dataclasses.replace(cfg, **changes) if changes else cfg
    return CellSimulation(scenario=s, assembly=true_asm, env_config=true_cfg, gains=base, declared=declared)
