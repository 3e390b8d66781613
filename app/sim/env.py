"""The Gymnasium peg-in-hole environment `refit/PegInHole-v0` (method.md section 4).

    env = gymnasium.make("refit/PegInHole-v0", assembly_object=OBJ, gains=GAINS, config=EnvConfig())

- OBJ: the geometry contract as a dict, a path to a JSON file, an `AssemblyObject` or an `Assembly`.
- GAINS: `app.control.etcl.Gains`, a dict of the six gains, or None: ETCL gains (theorem law)
  from the cuboid of the object's preset group with its whole-insertion base gains (step 8;
  `default_gains(asm, "table1")` for Table 1's), group A for objects that are not presets.
- observation: float32 (12,), s = [r, F] normalised (`ObservationScale`): the TCP pose relative to
  the hole's nominal axis and top surface, and the gravity-compensated wrist wrench.
- action: Box(-1, 1, (6,)), the revision factors a of eq. 12: K_eff = (1 + a) o K. Zeros give the
  constant-gain controller.
- reward (eq. 11): r = -h_z z_n - h_F ||F_xyz|| - h_M ||M_xyz||, with z_n = (z_tip + L) / L the
  remaining insertion as a fraction of L (1 at the top surface, 0 at full depth) and F, M the true
  contact wrench in {A} (`reward_wrench="estimate"`: the controller's F_dec from the noisy, filtered
  reading). A failure adds -penalty.
- episode end: success (terminated) when the true inserted length has reached L - tolerance and the
  peg was held there for `hold_steps` periods (the end stage; the feed stops at L); failure
  (terminated, penalised) when |F_dec| or |M_dec| passes its limit; truncation at `max_steps`.
- info: p (true state [d_x, d_y, l, alpha, beta, gamma]), contact_wrench (true, in {A}),
  success, failure (reason or ""), gains_effective, tcp (TCP pose), f_dec, depth (estimate),
  hold_steps (periods since full depth was first reached), end_force_rms_n (RMS |F| over them).
- `reset(seed=...)` draws the start from the seeded RNG (`initial_pose`); `options={"pose": r}` starts
  from a given TCP pose instead.
- `env.unwrapped.get_state()` / `set_state(snapshot)`: save and restore simulator, controller,
  step counter, hold, last reading, filter and RNG; stepping afterwards is bit-identical (without
  `safety`: the supervisor's history is not in the snapshot).
- `safety` (step 17, `app.control.supervisor.SafetyConfig` or its dict, default None: none): the tare
  (in `reset`, the robot held still for its readings before the episode's clock starts; they are kept
  in `tare_readings`) and the safety supervisor between the action and the compliance law, the same
  code as the bundle's runtime (`supervised_step`); `env.unwrapped.safety.report()` says what they did.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from app.control.controller import ControllerConfig, MHCCController, ObservationScale, decouple, observe, reject_unknown_fields
from app.control.etcl import Gains, reconfigure
from app.control.geometry import Assembly, load_assembly_object
from app.sim.plant import Plant
from app.sim.scene import Scene, SceneConfig, build_scene

ENV_ID = "refit/PegInHole-v0"


@dataclass(frozen=True)
class EnvConfig:
    """Environment parameters (docs/method.md, "The environment")."""

    #: control period T [s]; the physics timestep is `scene.timestep_s`
    control_period_s: float = 0.01
    #: scene parameters (timestep, contact elements, robot stiffness, ...)
    scene: SceneConfig = field(default_factory=SceneConfig)
    #: truncation after this many control steps
    max_steps: int = 400
    #: feed speed along -Z [m/s]
    feed_speed_m_per_s: float = 0.015
    #: F_ref_z of the compliance law [N]
    f_ref_z_n: float = 0.0
    #: per-axis saturation of the TCP increment per control period (m, m, m, rad, rad, rad)
    max_increment: tuple[float, ...] = (4e-4, 4e-4, 4e-4, 0.005, 0.005, 0.005)
    #: failure when |F_dec[:3]| [N] or |F_dec[3:]| [N m] passes these
    force_limit_n: float = 50.0
    moment_limit_nm: float = 2.0
    #: reward coefficients of eq. 11: per unit of z_n, per N, per N m. Step 3 lowered h_z (1 -> 0.1) and
    #: raised h_F (0.05 -> 0.5) and h_M (1 -> 10): with the constant feed the z term is the same for every
    #: policy and was 97 % of the return, so no two agents differed by more than the noise (docs/method.md)
    h_z: float = 0.1
    h_f: float = 0.5
    h_m: float = 10.0
    #: failure penalty: fixed part plus this much per remaining step (so that failing never pays)
    failure_penalty: float = 50.0
    failure_penalty_per_step: float = 1.0
    #: full depth: the true inserted length l >= L - tolerance [mm] (step 8: 0.5 -> 0.2, the episode now
    #: runs to l = L, where the feed stops, and holds there)
    success_tolerance_mm: float = 0.2
    #: initial errors, uniform in a disc: lateral radius [mm], tilt [deg]; yaw uniform in +-[deg]
    #: (step 3 widened them from 0.6 mm / 1 deg: more contact to correct, still within the 1 mm chamfer)
    initial_lateral_mm: float = 0.9
    initial_tilt_deg: float = 3.0
    initial_yaw_deg: float = 0.5
    #: height of the peg's lowest point above the top surface at the start [mm]
    start_height_mm: float = 0.5
    #: wrist sensor noise per reading, Gaussian standard deviation of forces [N] and moments [N m].
    #: Step 8 default: a real wrist F/T sensor's signal noise at the 100 Hz control rate (the Robotiq
    #: FT 300-S, a common sensor of force-controlled assembly cells, specifies 0.1 N at 100 Hz; 0.005 N m
    #: is the moment noise of the same class of sensor, docs/method.md "Step 8")
    force_noise_n: float = 0.1
    moment_noise_nm: float = 0.005
    #: step 17: the sensor's constant offset per axis, forces [N] and moments [N m] in the sensor frame, added
    #: after the noise to every reading, the tare's included (so a tare removes it; without one it stays).
    #: Zero: today's simulation
    force_bias_n: tuple[float, ...] = (0.0, 0.0, 0.0)
    moment_bias_nm: tuple[float, ...] = (0.0, 0.0, 0.0)
    #: step 17: the bias LEFT AFTER TARING, forces [N] and moments [N m] per axis, sensor frame: added from the
    #: episode's first reading on, after the tare's readings in `reset` (a tare cannot see it: drift since the
    #: tare, a tare taken in another pose). The cell model's bias (`app.sim.cell`) is this one; without a tare
    #: it reads exactly as `force_bias_n` does. Zero: today's simulation
    residual_force_bias_n: tuple[float, ...] = (0.0, 0.0, 0.0)
    residual_moment_bias_nm: tuple[float, ...] = (0.0, 0.0, 0.0)
    #: step 17: whole control periods between a reading and the execution of the increment computed from
    #: it (a robot's command pipeline; the increment is held back this long). 0: today's loop
    control_latency_periods: int = 0
    #: cutoff of the controller's first-order low-pass on the wrench [Hz] (`ControllerConfig`); 0: off
    wrench_filter_hz: float = 10.0
    #: the end stage: after reaching full depth the peg is held there for this many control periods;
    #: success needs full depth at the end of the hold, within the force limits
    hold_steps: int = 30
    #: which wrench the reward's force and moment terms measure: "contact" (the true contact wrench on
    #: the peg in {A}: what the task should minimise; the sensor noise is not the policy's doing) or
    #: "estimate" (the controller's F_dec from the filtered, noisy reading, eq. 11 literally)
    reward_wrench: str = "contact"
    #: observation scales
    obs_scale: ObservationScale = field(default_factory=ObservationScale)

    def __post_init__(self) -> None:
        if self.reward_wrench not in ("contact", "estimate"):
            raise ValueError("reward_wrench: 'contact' or 'estimate'")
        if self.hold_steps < 0:
            raise ValueError("hold_steps: must be >= 0")
        for name in ("force_bias_n", "moment_bias_nm", "residual_force_bias_n", "residual_moment_bias_nm"):
            v = getattr(self, name)
            if len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
                raise ValueError(f"{name}: three finite numbers (x, y, z, sensor frame)")
        if isinstance(self.control_latency_periods, bool) or not isinstance(self.control_latency_periods, int) \
                or not 0 <= self.control_latency_periods <= 100:
            raise ValueError("control_latency_periods: an integer, 0 to 100")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["max_increment"] = list(self.max_increment)
        # the cell model's fields (step 17) are written only when set: every record made before them (the
        # presets' recorded tuning, bundles' manifests, the envs' cache keys) reads the same
        for name, default in CELL_FIELD_DEFAULTS.items():
            if d[name] == default:
                del d[name]
            elif isinstance(d[name], tuple):
                d[name] = list(d[name])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        reject_unknown_fields(cls, d, "env config")
        d = dict(d)
        if isinstance(d.get("scene"), dict):
            d["scene"] = SceneConfig.from_dict(d["scene"])
        if isinstance(d.get("obs_scale"), dict):
            d["obs_scale"] = ObservationScale.from_dict(d["obs_scale"])
        if "max_increment" in d:
            d["max_increment"] = tuple(d["max_increment"])
        for name in ("force_bias_n", "moment_bias_nm", "residual_force_bias_n", "residual_moment_bias_nm"):
            if isinstance(d.get(name), list):
                d[name] = tuple(d[name])
        return cls(**d)


#: the cell model's fields of EnvConfig and their defaults (today's simulation), left out of `to_dict`
CELL_FIELD_DEFAULTS = {"force_bias_n": (0.0, 0.0, 0.0), "moment_bias_nm": (0.0, 0.0, 0.0),
                       "residual_force_bias_n": (0.0, 0.0, 0.0), "residual_moment_bias_nm": (0.0, 0.0, 0.0),
                       "control_latency_periods": 0}


def _safety_layer(safety: Any, controller: ControllerConfig):
    """The env's `SafetyLayer` from a `SafetyConfig`, its dict (the manifest's `supervisor` / `tare` blocks)
    or None (none: today's env)."""
    if safety is None:
        return None
    from app.control.supervisor import SafetyConfig, SafetyLayer

    cfg = safety if isinstance(safety, SafetyConfig) else SafetyConfig.from_dict(safety)
    return SafetyLayer(controller, cfg) if cfg.active else None


def preset_group(assembly: Assembly) -> str | None:
    """The preset group whose object this is (same contract), or None."""
    from app.presets import all_presets

    for p in all_presets():
        if p.assembly.spec == assembly.spec:
            return p.group
    return None


def default_gains(assembly: Assembly, base: str = "insertion") -> Gains:
    """ETCL gains (theorem law) from the tuned cuboid of the object's group (group A otherwise), with
    the base gains `base` ("insertion": tuned on the whole insertion in this simulation, step 8;
    "table1": Table 1's)."""
    from app.presets import base_reference

    group = preset_group(assembly) or "A"
    return reconfigure(assembly, [base_reference(group, base)], "theorem").gains


def to_gains(gains: Any, assembly: Assembly) -> Gains:
    if gains is None:
        return default_gains(assembly)
    if isinstance(gains, Gains):
        return gains
    if isinstance(gains, dict):
        return Gains.from_dict(gains)
    arr = np.asarray(gains, dtype=float).reshape(-1)
    if arr.shape != (6,):
        raise ValueError("gains: a Gains, a dict of the six gains, six numbers, or None")
    return Gains(*arr.tolist())


def controller_config(scene: Scene, cfg: EnvConfig) -> ControllerConfig:
    """The controller's configuration for a scene: tool offsets and mass from the scene."""
    return ControllerConfig(
        control_period_s=cfg.control_period_s,
        feed_speed_m_per_s=cfg.feed_speed_m_per_s,
        f_ref_z_n=cfg.f_ref_z_n,
        depth_m=scene.depth_m,
        sensor_to_tip_m=scene.sensor_to_tip_m,
        tcp_to_tip_m=0.0,
        tool_mass_kg=scene.peg_mass_kg,
        tool_com_to_tip_m=scene.peg_com_to_tip_m,
        max_increment=cfg.max_increment,
        wrench_filter_hz=cfg.wrench_filter_hz,
    )


class PegInHoleEnv(gym.Env):
    """Peg-in-hole insertion under the MHCC controller; the agent chooses the revision factors."""

    metadata = {"render_modes": []}

    def __init__(self, assembly_object: Any, gains: Any = None, config: EnvConfig | dict | None = None,
                 safety: Any = None):
        super().__init__()
        if isinstance(config, dict):
            config = EnvConfig.from_dict(config)
        self.config: EnvConfig = config or EnvConfig()
        self.assembly: Assembly = load_assembly_object(assembly_object)
        self.gains: Gains = to_gains(gains, self.assembly)
        self.scene: Scene = build_scene(self.assembly, self.config.scene, self.config.control_period_s)
        self.plant = Plant(self.scene)
        self.controller_config = controller_config(self.scene, self.config)
        self.controller = MHCCController(self.gains, self.controller_config)
        # step 17: the safety supervisor and the tare around the compliance law (app/control/supervisor.py),
        # the same code as the bundle's runtime; None (the default): today's controller, bit for bit
        self.safety = _safety_layer(safety, self.controller_config)
        #: the tare's readings of the last reset, (pose, raw reading) each: what a runtime is given meanwhile
        self.tare_readings: list[tuple[np.ndarray, np.ndarray]] = []
        self.observation_space = spaces.Box(
            -self.config.obs_scale.clip, self.config.obs_scale.clip, shape=(12,), dtype=np.float32
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        self._depth = self.scene.depth_m
        self._success_l = self._depth - self.config.success_tolerance_mm * 1e-3
        self._t = 0
        self._hold, self._hold_f2 = 0, 0.0
        self._wrench = np.zeros(6)
        self._dec = None
        bias = np.array([*self.config.force_bias_n, *self.config.moment_bias_nm], dtype=float)
        self._bias = bias if np.any(bias) else None  # None: no addition at all (today's numbers, bit for bit)
        residual = np.array([*self.config.residual_force_bias_n, *self.config.residual_moment_bias_nm], dtype=float)
        self._residual = residual if np.any(residual) else None
        self._residual_on = True  # off only during `reset`'s tare readings
        self._latency = self.config.control_latency_periods
        self._pending: deque = deque()

    # -- helpers --------------------------------------------------------------------------
    def _read(self) -> None:
        """One wrist reading (with the sensor's noise), filtered and decoupled by the controller."""
        w = self.plant.sensor_wrench()
        c = self.config
        if c.force_noise_n > 0:
            w[:3] += self.np_random.normal(0.0, c.force_noise_n, 3)
        if c.moment_noise_nm > 0:
            w[3:] += self.np_random.normal(0.0, c.moment_noise_nm, 3)
        if self._bias is not None:
            w += self._bias
        if self._residual is not None and self._residual_on:
            w += self._residual
        self._wrench = w
        self._pose = self.plant.pose()
        self._dec = self.controller.read(self._pose, w)

    @property
    def reading(self) -> np.ndarray:
        """The last raw wrist reading, noise included (what a bundle's runtime is given)."""
        return self._wrench.copy()

    def _obs(self) -> np.ndarray:
        return observe(self._pose, self._dec.wrench_comp, self._depth, self.config.obs_scale)

    def _info(self, success: bool = False, failure: str = "", state=None) -> dict:
        p, w = state if state is not None else self.plant.state_and_contact()
        return {
            "p": p,
            "contact_wrench": w,
            "success": success,
            "failure": failure,
            "gains_effective": np.array(self.controller.last_gains_eff),
            "tcp": self._pose.copy(),
            "f_dec": np.array(self._dec.f_dec),
            "depth": self._dec.depth_m,
            "hold_steps": self._hold,
            "end_force_rms_n": self.end_force_rms_n(),
        }

    def end_force_rms_n(self) -> float | None:
        """RMS of the true contact force |F| over the hold so far (None before full depth)."""
        return math.sqrt(self._hold_f2 / self._hold) if self._hold else None

    def initial_pose(self) -> np.ndarray:
        """Random initial TCP pose from the environment's RNG (documented ranges)."""
        c, rng = self.config, self.np_random
        r = c.initial_lateral_mm * 1e-3 * math.sqrt(rng.uniform())
        phi = rng.uniform(0, 2 * math.pi)
        t = math.radians(c.initial_tilt_deg) * math.sqrt(rng.uniform())
        psi = rng.uniform(0, 2 * math.pi)
        yaw = math.radians(c.initial_yaw_deg) * rng.uniform(-1, 1)
        tilt = (t * math.cos(psi), t * math.sin(psi))
        lowest = self.assembly.section.R_hat_mm * 1e-3 * math.tan(t)
        z0 = c.start_height_mm * 1e-3 + lowest
        return np.array([r * math.cos(phi), r * math.sin(phi), z0, tilt[0], tilt[1], yaw])

    # -- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        pose = (options or {}).get("pose")
        pose = np.asarray(pose, dtype=float) if pose is not None else self.initial_pose()
        self.plant.set_pose(pose)
        self.plant.hold(2)  # let the servo take the peg's weight
        self.controller = MHCCController(self.gains, self.controller_config)
        self._t = 0
        self._hold, self._hold_f2 = 0, 0.0
        self._pending = deque(np.zeros(6) for _ in range(self._latency))
        self._residual_on = False  # the tare's readings (if any) do not see the bias left after taring
        self.tare_readings = []
        if self.safety is not None:
            self.safety.reset()
            while self.safety.taring:  # the robot still, in free space: its readings give the sensor's bias
                self._read()
                self.tare_readings.append((self._pose.copy(), self._wrench.copy()))
                self.safety.add_tare_reading(self._pose, self._wrench)
                self.plant.hold(1)
            self.controller.reset()  # the filter starts at the first tared reading, as the runtime's does
            self.controller.wrench_offset = self.safety.tare_offset
        self._residual_on = True
        self._read()
        return self._obs(), self._info()

    def step(self, action):
        if self.safety is not None:
            from app.control.supervisor import supervised_step

            return self.advance(supervised_step(self.controller, self.safety, self._pose, self._dec, action))
        dr = self.controller.step(self._pose, self._wrench, action, decoupled=self._dec)
        return self.advance(dr)

    def advance(self, increment):
        """Execute one TCP increment (from this env's controller or a bundle's runtime) and judge it:
        the Gymnasium step tuple. Every controller is measured by this one function."""
        if self._latency:  # the robot executes the increment computed `latency` periods ago
            self._pending.append(np.array(increment, dtype=float))
            increment = self._pending.popleft()
        self.plant.step(increment)
        self._t += 1
        self._read()
        c = self.config
        state = self.plant.state_and_contact()
        f = self._dec.f_dec
        fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        mn = math.sqrt(f[3] * f[3] + f[4] * f[4] + f[5] * f[5])
        w = state[1]
        f_contact = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        if c.reward_wrench == "contact":
            rf, rm = f_contact, math.sqrt(w[3] * w[3] + w[4] * w[4] + w[5] * w[5])
        else:
            rf, rm = fn, mn
        z_n = (self._dec.p_tip[2] + self._depth) / self._depth
        reward = -c.h_z * z_n - c.h_f * rf - c.h_m * rm
        at_depth = bool(state[0][2] >= self._success_l)
        if self._hold or at_depth:  # the end stage: counted from the first period at full depth
            self._hold += 1
            self._hold_f2 += f_contact * f_contact
        success = at_depth and self._hold > c.hold_steps
        failure = ""
        if fn > c.force_limit_n:
            failure = "force limit"
        elif mn > c.moment_limit_nm:
            failure = "moment limit"
        if failure:
            success = False
            reward -= c.failure_penalty + c.failure_penalty_per_step * (c.max_steps - self._t)
        terminated = success or bool(failure)
        truncated = (not terminated) and self._t >= c.max_steps
        return self._obs(), float(reward), terminated, truncated, self._info(success, failure, state)

    # -- snapshots ------------------------------------------------------------------------
    def get_state(self) -> dict:
        """A restorable snapshot of simulator, controller, step counter, last reading and RNG."""
        return {
            "plant": self.plant.get_state(),
            "t": self._t,
            "hold": (self._hold, self._hold_f2),
            "wrench": self._wrench.copy(),
            "pose": self._pose.copy(),
            "controller": copy.deepcopy((self.controller.last, self.controller.last_gains_eff, self.controller.filtered)),
            "rng": copy.deepcopy(self.np_random.bit_generator.state),
            "pending": [a.copy() for a in self._pending],
        }

    def set_state(self, snapshot: dict) -> None:
        self.plant.set_state(snapshot["plant"])
        self._t = snapshot["t"]
        self._hold, self._hold_f2 = snapshot["hold"]
        self._wrench = snapshot["wrench"].copy()
        self._pose = snapshot["pose"].copy()
        self.controller.last, self.controller.last_gains_eff, self.controller.filtered = copy.deepcopy(snapshot["controller"])
        self._dec = decouple(self._pose, self.controller.filtered, self.controller_config)
        self.np_random.bit_generator.state = copy.deepcopy(snapshot["rng"])
        self._pending = deque(a.copy() for a in snapshot.get("pending", ()))
