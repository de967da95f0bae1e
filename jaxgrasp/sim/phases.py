"""The phase schedule of one grasp as an open-loop control sequence.

Phases (PhaseConfig, fixed lengths in steps of dt): pregrasp -> approach -> close -> lift ->
hold (with the shake). Arm actuators are the Gen3's joint position servos: their commands are
joint targets interpolated between the IK configurations with a smoothstep (zero velocity at
both ends); the gripper actuator's command ramps from open to closed. The sequence is computed
once, in numpy, and fed unchanged to every engine: the C engine's rollout gets it as its
control array, MJX scans over it, so both see bit-identical commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxgrasp.sim.arm import GraspPlan
from jaxgrasp.sim.scene import Scene

PHASES = ("pregrasp", "approach", "close", "lift", "hold")


@dataclass(frozen=True)
class Schedule:
    """Step counts per phase and the step index at each phase's end (after that step)."""

    steps: dict[str, int]

    @property
    def total(self) -> int:
        return sum(self.steps.values())

    @property
    def record(self) -> tuple[int, ...]:
        """The phases' end steps in PHASES order: the `record` of a grasp's rollout."""
        return tuple(self.ends.values())

    @property
    def ends(self) -> dict[str, int]:
        out, t = {}, 0
        for name in PHASES:
            t += self.steps[name]
            out[name] = t
        return out


def _n(seconds: float, dt: float) -> int:
    return max(1, int(round(seconds / dt)))


def schedule(scene: Scene) -> Schedule:
    ph, dt = scene.config.phases, scene.config.physics.timestep
    return Schedule({name: _n(getattr(ph, name), dt) for name in PHASES})


def _smooth(n_move: int, n_total: int) -> np.ndarray:
    """(n_total,) 0 -> 1 over the first n_move steps (smoothstep), then 1."""
    s = np.clip(np.arange(1, n_total + 1) / n_move, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _move(q0, q1, n_move: int, n_total: int) -> np.ndarray:
    s = _smooth(n_move, n_total)[None, :, None]
    return q0[:, None] + s * (q1 - q0)[:, None]


def _shake(plan: GraspPlan, n_hold: int, n_shake: int, hz: float, dt: float) -> np.ndarray:
    """(N, n_hold, 7) joint offsets: still, y-shake, z-shake (one half of n_shake each), still."""
    start = (n_hold - n_shake) // 2
    t = np.arange(n_shake) * dt
    wave = np.sin(2.0 * np.pi * hz * t)
    half = n_shake // 2
    out = np.zeros((len(plan.q_lift), n_hold, 7))
    out[:, start : start + half] = wave[None, :half, None] * plan.dq_shake[:, None, 0]
    out[:, start + half : start + n_shake] = wave[None, half:, None] * plan.dq_shake[:, None, 1]
    return out


def grasp_controls(scene: Scene, plan: GraspPlan) -> np.ndarray:
    """Controls (N, total steps, nu) float64 of the schedule for each planned grasp."""
    ph, dt = scene.config.phases, scene.config.physics.timestep
    sch = schedule(scene)
    st = sch.steps
    n = len(plan.q_grasp)
    arm = np.concatenate(
        [
            np.repeat(plan.q_pre[:, None], st["pregrasp"], axis=1),
            _move(plan.q_pre, plan.q_grasp, _n(ph.approach_move, dt), st["approach"]),
            np.repeat(plan.q_grasp[:, None], st["close"], axis=1),
            _move(plan.q_grasp, plan.q_lift, _n(ph.lift_move, dt), st["lift"]),
            plan.q_lift[:, None] + _shake(plan, st["hold"], _n(ph.shake, dt), ph.shake_hz, dt),
        ],
        axis=1,
    )
    close = _smooth(_n(ph.close_ramp, dt), st["close"])
    grip01 = np.concatenate(
        [np.zeros(st["pregrasp"] + st["approach"]), close, np.ones(st["lift"] + st["hold"])]
    )
    ctrl = np.zeros((n, sch.total, scene.model.nu))
    ctrl[:, :, scene.arm_act] = arm
    span = scene.grip_closed - scene.grip_open
    ctrl[:, :, scene.grip_act] = scene.grip_open + grip01[None] * span
    return ctrl
