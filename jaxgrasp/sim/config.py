"""Configuration of the grasp trials: physics, scene layout, phase schedule, success rule.

Every number is named once here, with the reason it has its value. Meters, seconds, radians,
kilograms; the world frame has z up and the table top at z = 0 (docs/contracts.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from jaxgrasp.errors import InputError

IMPLS = ("c", "jax", "warp")


MJX_CAPS = ("max_geom_pairs", "max_contact_points")  # MJX's numerics; PhysicsConfig.mjx_*


@dataclass(frozen=True)
class PhysicsConfig:
    """Simulation options and contact parameters (MuJoCo units: m, s, kg).

    timestep: 0.002 s, MuJoCo's default; a grasp is ~5 s = ~2600 steps (docs/sim_protocol.md).
      Stable with the Gen3's stiffest servo (kp 2000 on a link of ~0.04 kg m^2 reflected
      inertia: period ~2 pi sqrt(0.04 / 2000) = 0.028 s, 14 steps) under implicitfast.
    integrator: "implicitfast", the Menagerie Gen3's own option (the servos' kv damping is
      integrated implicitly); MJX supports it.
    cone: "elliptic", as Menagerie's robotiq_2f85 models: the exact friction cone. The
      pyramidal cone's softer, anisotropic friction lets a pinched object creep.
    impratio: 10, as Menagerie's robotiq_2f85: friction constraints 10x stiffer than normal
      ones, which removes most of the slow slip of a held object (MuJoCo's documentation
      recommends impratio > 1 with elliptic cones for grasping).
    iterations / ls_iterations: Newton solver caps, MuJoCo's defaults (100 / 50). Both
      engines stop at MuJoCo's tolerance (Newton takes 1-10 iterations here), so the caps
      cost nothing when it converges. Fewer line-search iterations leave a pinch's friction
      unconverged: with 20, 11 of 32 centred top grasps of the box slid 2-23 cm during the
      shake; with 30 or more, none moved over 1 mm.
    pad_friction: (sliding, torsional, rolling) of the 2F-85 pads, Menagerie's values
      (silicone on household objects, mu ~ 1). The pads have geom priority, so their friction
      and condim are used in every pad contact.
    pad_condim: 4. Torsional friction at the two pads is what stops a pinched object from
      swinging about the closing axis (a two-point pinch has no other torque about it).
    object_friction: (sliding, torsional, rolling) 0.5: cardboard / plastic / painted metal on
      a wooden table (engineering tables: 0.3-0.6). MuJoCo takes the element-wise max of the
      two geoms, so the table's is the same.
    object_condim: 3 (sliding friction only) against the table and the arm.
    density: 800 kg/m^3, a household object's mass over its mesh volume (YCB objects with a
      published mass get that instead: objects.YCB_MASS_KG). YCB's published
      masses (Calli et al. 2015) over the volumes of the meshes in JAXGRASP_YCB_ROOT give
      190 (chips can, cracker box) to 1540 kg/m^3 (power drill), median 830 over 12 objects
      (apple, baseball, bleach, chips can, cracker box, drill, gelatin box, meat can, mug,
      mustard, soup can, sugar box).
    min_mass: 0.01 kg, so tiny objects keep a well-conditioned mass matrix.
    mjx_max_geom_pairs / mjx_max_contact_points: MJX's own contact caps (the model's
      "max_geom_pairs" and "max_contact_points" numerics; MuJoCo's C engine ignores them).
      max_geom_pairs runs each collision function only on that many of its pairs, the
      nearest by bounding sphere (planes are exempt); max_contact_points keeps that many of
      each condim's contacts, the deepest. Both shrink MJX's fixed contact and constraint
      arrays (104 slots and 352 constraint rows per world for a two-hull object, 56 and 208
      with the caps), whose every row the solver evaluates at every line-search step. -1: no
      cap. Default 8 and 32: on an H100 (4096 worlds of the cracker box, 300 steps of its
      grasp, early line search) they stepped 3.9x faster than no caps (291 k against 75 k
      env-steps/s), and with them MJX gave the C engine's outcome on 48 of 48 whole grasp
      executions (box, cracker box, mug: README, "Simulation").
    mjx_batch_hulls: MJX only: collide every robot geom type with all of the object's hulls
      in one call instead of one call per hull (`sim.hull_batch`): the same pairs, caps and
      contact order as MJX's per-mesh groups, the contacts equal to float32 rounding, with
      3 collision calls in place of 3 per hull to trace and compile.
    gravcomp: gravity compensation of the robot's own bodies, as Kinova's low-level
      controller does; without it the kp = 2000 servos sag ~0.01 rad under the arm's weight
      (~8 mm at the tool). The held object's weight is not compensated.
    """

    timestep: float = 0.002
    integrator: str = "implicitfast"
    cone: str = "elliptic"
    impratio: float = 10.0
    iterations: int = 100
    ls_iterations: int = 50
    pad_friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    pad_condim: int = 4
    object_friction: tuple[float, float, float] = (0.5, 0.005, 0.0001)
    object_condim: int = 3
    density: float = 800.0
    min_mass: float = 0.01
    mjx_max_geom_pairs: int = 8
    mjx_max_contact_points: int = 32
    mjx_batch_hulls: bool = True
    gravcomp: bool = True

    def __post_init__(self):
        if not (0 < self.timestep <= 0.01):
            raise InputError(f"physics: timestep must be in (0, 0.01] s, got {self.timestep}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise InputError(f"physics: cone must be elliptic or pyramidal, got {self.cone!r}")
        if self.density <= 0 or self.impratio < 1:
            raise InputError("physics: need density > 0 and impratio >= 1")
        for name in MJX_CAPS:
            cap = getattr(self, f"mjx_{name}")
            if cap != -1 and cap < 1:
                raise InputError(f"physics: mjx_{name} must be -1 (no cap) or >= 1, got {cap}")


@dataclass(frozen=True)
class LayoutConfig:
    """Where things stand (world frame, m).

    table_size: the table top, x and y extents, centred on the world origin: the same
      1.2 m x 1.2 m as jaxgrasp.data.camera.TABLE_EXTENT_M, so the rendered table and the
      simulated one agree. table_thickness: of the visual slab under z = 0.
    arm_base: the Gen3's base on the table top, 0.1 m inside the table's -x edge, facing +x:
      the paper's arm is mounted at the side of the table with the object in front of it.
    object_center / object_range: objects are placed around object_center with a uniform
      offset in [-object_range, object_range] along x and y and a uniform yaw (the dataset's
      jaxgrasp.data.scene.PlacementConfig, 0.45-0.65 m in front of the base).
    view_*: the paper's initial pose (arm still, the wrist camera seeing the table once from
      a side angle): the camera looks at view_target from view_distance at view_elevation
      above the horizontal, from view_azimuth about world z (180 deg = from the base's side;
      the extra 30 deg puts it to the robot's right, a side angle). Its values lie inside the
      training views' ranges (jaxgrasp.data.scene.ViewConfig: 0.35-0.7 m, 15-45 deg).
    """

    table_size: tuple[float, float] = (1.2, 1.2)
    table_thickness: float = 0.04
    arm_base: tuple[float, float, float] = (-0.5, 0.0, 0.0)
    object_center: tuple[float, float] = (0.0, 0.0)
    object_range: float = 0.1
    view_target: tuple[float, float, float] = (0.0, 0.0, 0.05)
    view_distance: float = 0.5
    view_elevation_deg: float = 40.0
    view_azimuth_deg: float = 210.0


@dataclass(frozen=True)
class PhaseConfig:
    """The fixed-length phases of one grasp (seconds, meters). Same for every impl.

    settle: the object alone on the table (arm at the initial pose) before the camera looks.
    pregrasp: the arm is put at the pre-grasp configuration (IK) and held there.
    approach: joint targets move pre-grasp -> grasp (smoothstep) in approach_move, then dwell.
    close: the gripper command ramps open -> closed in close_ramp, then holds.
    lift: joint targets move grasp -> lifted (lift_height up) in lift_move, then dwell.
    hold: still, then a shake of shake_amplitude at shake_hz along world y for one half of
      shake, along world z for the other, then still; 2 s in all.
    pregrasp_offset: 0.10 m back along the approach (the issue's protocol).
    """

    settle: float = 0.6
    pregrasp: float = 0.2
    approach: float = 1.0
    approach_move: float = 0.8
    close: float = 1.0
    close_ramp: float = 0.5
    lift: float = 1.0
    lift_move: float = 0.8
    hold: float = 2.0
    shake: float = 1.0
    shake_amplitude: float = 0.02
    shake_hz: float = 2.0
    pregrasp_offset: float = 0.10
    lift_height: float = 0.15

    def __post_init__(self):
        if self.approach_move > self.approach or self.close_ramp > self.close:
            raise InputError("phases: a move must fit in its phase")
        if self.lift_move > self.lift or self.shake > self.hold:
            raise InputError("phases: a move must fit in its phase")
        durations = (self.settle, self.pregrasp, self.approach, self.close, self.lift, self.hold)
        if min(durations) <= 0:
            raise InputError("phases: every phase must last > 0 s")


@dataclass(frozen=True)
class SuccessRule:
    """The success rule, fixed before any sweep (docs/sim_protocol.md).

    Success at the end of the hold: the object is off the table (no object-table contact and
    its centre of mass at least min_lift above where it started), touches both finger pads,
    and its centre of mass moved less than max_slip in the gripper's frame since the end of
    the close.
    touch_distance: a pad "touches" the object when their signed distance is below this (m).
    approach_push: the object moved more than this before the close: collision on approach.
    approach_block: the TCP ended the approach farther than this from the grasp pose (the
      hand was stopped by the table or the object; a fingertip merely resting on the table
      does not count): collision on approach.
    max_speed: any |qvel| above this (m/s or rad/s) or a non-finite state is "invalid".
    ik_position_tol / ik_angle_tol: an IK solution farther than this from its target pose is
    unreachable.
    """

    min_lift: float = 0.05
    max_slip: float = 0.02
    touch_distance: float = 0.001
    approach_push: float = 0.02
    approach_block: float = 0.01
    max_speed: float = 50.0
    max_extent: float = 3.0
    ik_position_tol: float = 0.002
    ik_angle_tol: float = math.radians(1.0)


@dataclass(frozen=True)
class SimConfig:
    """Everything a trial depends on; defaults are the protocol of docs/sim_protocol.md."""

    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    phases: PhaseConfig = field(default_factory=PhaseConfig)
    success: SuccessRule = field(default_factory=SuccessRule)
    grasps_per_trial: int = 5  # the paper tries the top 5 grasps


def with_mjx_caps(pairs: int, points: int, batch_hulls: bool = True) -> SimConfig:
    """The default SimConfig with MJX's contact caps set (`PhysicsConfig.mjx_max_geom_pairs`,
    `mjx_max_contact_points`; -1: no cap) and its hulls batched or not (`mjx_batch_hulls`)."""
    physics = PhysicsConfig(mjx_max_geom_pairs=pairs, mjx_max_contact_points=points,
                            mjx_batch_hulls=batch_hulls)  # fmt: skip
    return SimConfig(physics=physics)


def check_impl(impl: str) -> str:
    """impl, checked: "c" (MuJoCo's C engine), "jax" (MJX) or "warp" (MJX on MuJoCo Warp)."""
    if impl not in IMPLS:
        raise InputError(f"unknown impl {impl!r}: one of {', '.join(IMPLS)}")
    return impl
