"""The simulated plant: a compiled scene and its MjData, moved one control period at a time.

`Plant.step(increment)` executes a TCP increment as a ramp over the first part of the control
period (the servo targets are integrated from a constant velocity command) and lets the robot
settle for the rest (`SceneConfig.ramp_fraction`), with the sensors evaluated on the last physics
step only: the plant is then close to quasi-static at the reading, as the proof of ETCL assumes. Everything else reads the state:

- `pose()`: the TCP pose r (the robot's joint positions: x, y, z and R = Rx Ry Rz angles);
- `sensor_wrench()`: the wrist reading, the wrench the peg exerts on the flange, sensor frame;
- `true_state()`: p = [d_x, d_y, l, alpha, beta, gamma] of eq. 1 from the peg's true pose;
- `contact_wrench()`: the true contact wrench on the peg in {A} (hole axes, moments about {A}).

`get_state()` / `set_state()` save and restore the full integration state (mjSTATE_INTEGRATION:
time, qpos, qvel, act, warm start, ctrl, ...), after which stepping is bit-identical.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from app.sim.scene import Scene

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
_SENSOR_OFF = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)


class Plant:
    def __init__(self, scene: Scene):
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        self.n_substeps = scene.n_substeps
        self.period = scene.control_period_s
        ramp = scene.config.ramp_fraction
        self._ramp_steps = min(max(1, round(ramp * self.n_substeps)), self.n_substeps)
        self._settle_steps = self.n_substeps - self._ramp_steps
        self._ramp_time = self._ramp_steps * self.model.opt.timestep
        self._ramp_rate = 1.0 / self._ramp_time
        self._state_size = mujoco.mj_stateSize(self.model, _STATE)
        self._peg = scene.peg_body
        # the contact on the peg arrives on the peg body and on its welded sector bodies
        self._peg_bodies = [int(b) for b in scene.peg_bodies]
        self._depth = scene.depth_m
        self._root = int(self.model.body_rootid[self._peg])

    # -- motion ---------------------------------------------------------------------------
    def set_pose(self, pose) -> None:
        """Teleport the robot (and its servo targets) to a TCP pose, at rest, and evaluate."""
        d = self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[:6] = pose
        d.act[:6] = pose
        mujoco.mj_forward(self.model, d)

    def step(self, increment) -> None:
        """One control period: ramp the servo targets by `increment` (6,) over the first
        `ramp_steps` physics steps (all of them by default), let the robot settle for the rest,
        and read the sensors on the last physics step."""
        m, d = self.model, self.data
        d.ctrl[:6] = increment
        d.ctrl[:6] *= self._ramp_rate
        m.opt.disableflags |= _SENSOR_OFF
        if self._settle_steps:
            mujoco.mj_step(m, d, nstep=self._ramp_steps)
            d.ctrl[:6] = 0.0
            if self._settle_steps > 1:
                mujoco.mj_step(m, d, nstep=self._settle_steps - 1)
        elif self._ramp_steps > 1:
            mujoco.mj_step(m, d, nstep=self._ramp_steps - 1)
        m.opt.disableflags &= ~_SENSOR_OFF
        mujoco.mj_step(m, d)

    def hold(self, periods: int = 1) -> None:
        for _ in range(periods):
            self.step(np.zeros(6))

    def target(self) -> np.ndarray:
        """The servo targets (the commanded TCP pose)."""
        return self.data.act[:6].copy()

    # -- reading --------------------------------------------------------------------------
    def pose(self) -> np.ndarray:
        return self.data.qpos[:6].copy()

    def sensor_wrench(self) -> np.ndarray:
        """Wrench the peg exerts on the flange, sensor frame, moments about the sensor [N, N m]."""
        # MuJoCo's force/torque sensors give the force the parent (flange) exerts on the child (peg)
        return -self.data.sensordata[:6].copy()

    def peg_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Position of the peg tip and rotation of the peg in the hole frame."""
        d = self.data
        return d.xpos[self._peg].copy(), d.xmat[self._peg].reshape(3, 3).copy()

    def true_state(self) -> np.ndarray:
        """p = [d_x, d_y, l, alpha, beta, gamma] of the peg relative to the hole (eq. 1)."""
        return self.state_and_contact()[0]

    def contact_wrench(self) -> np.ndarray:
        """True contact wrench on the peg in {A}: hole axes, moments about {A} (from the last step's
        sensor stage, which computes the constraint forces per body)."""
        return self.state_and_contact()[1]

    def state_and_contact(self) -> tuple[np.ndarray, np.ndarray]:
        """(true_state(), contact_wrench()) from one read of the peg's frame."""
        d = self.data
        tip = d.xpos[self._peg].tolist()
        m = d.xmat[self._peg].tolist()  # row-major 3x3
        ax = (m[2], m[5], m[8])  # the peg axis (third column)
        depth = min(max(-tip[2], 0.0), self._depth)
        h = 0.5 * depth
        a = (tip[0] + h * ax[0], tip[1] + h * ax[1], tip[2] + h * ax[2])
        p = np.array(
            [
                a[0],
                a[1],
                depth,
                math.atan2(-ax[1], ax[2]),
                math.atan2(ax[0], math.hypot(ax[1], ax[2])),
                math.atan2(m[3] - m[1], m[0] + m[4]),
            ]
        )
        c = d.subtree_com[self._root].tolist()
        r = (c[0] - a[0], c[1] - a[1], c[2] - a[2])
        # [torque about c, force]; every body's is about the same point c, so they add
        ext = d.cfrc_ext
        t = ext[self._peg].tolist() if len(self._peg_bodies) == 1 else ext[self._peg_bodies].sum(axis=0).tolist()
        f = t[3:]
        w = np.array(
            [
                f[0],
                f[1],
                f[2],
                t[0] + r[1] * f[2] - r[2] * f[1],
                t[1] + r[2] * f[0] - r[0] * f[2],
                t[2] + r[0] * f[1] - r[1] * f[0],
            ]
        )
        return p, w

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far (name -> count), only those that occurred."""
        out = {}
        for name, w in mujoco.mjtWarning.__members__.items():
            if name == "mjNWARNING":
                continue
            n = int(self.data.warning[int(w)].number)
            if n:
                out[name] = n
        return out

    # -- snapshots ------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        buf = np.empty(self._state_size)
        mujoco.mj_getState(self.model, self.data, buf, _STATE)
        return buf

    def set_state(self, buf: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, buf, _STATE)
        # re-evaluate positions, forces and sensors of the restored state
        mujoco.mj_forward(self.model, self.data)


def state_from_frame(tip: np.ndarray, rot: np.ndarray, depth_m: float) -> np.ndarray:
    """p from the peg tip position and rotation (hole frame): {A} at the middle of the inserted part."""
    axis = rot[:, 2]
    depth = min(max(-tip[2], 0.0), depth_m)
    a = tip + 0.5 * depth * axis
    alpha = math.atan2(-axis[1], axis[2])
    beta = math.atan2(axis[0], math.hypot(axis[1], axis[2]))
    gamma = math.atan2(rot[1, 0] - rot[0, 1], rot[0, 0] + rot[1, 1])
    return np.array([a[0], a[1], depth, alpha, beta, gamma])
