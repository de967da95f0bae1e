"""jaxgrasp.sim: grasp trials of a Kinova Gen3 + Robotiq 2F-85 in MuJoCo (docs/sim_protocol.md).

config       every number of the protocol (physics, layout, phases, success rule)
objects      objects as rigid bodies: convex hulls within MJX's limits, mass, inertia
scene        the MjSpec scene from the Menagerie models (mount, TCP site, table, object)
kinematics   FK and batched damped-least-squares IK in JAX, read from the MjModel
arm          the initial (viewing) pose; pre-grasp / grasp / lift IK per grasp; the shake
phases       the fixed-length phase schedule as one control sequence per grasp
engines      the same rollout on MuJoCo C ("c"), MJX ("jax") or MJX on Warp ("warp")
outcomes     the success rule and the failure causes, measured on recorded states
perception   the wrist camera's partial view (`jaxgrasp.perception.observe`) and its grasps
trials       reset + settle, execute_grasps (world-frame grasps -> outcomes), the planner check
trial_loop   the trial loop with a pluggable perception step and resume files; run_trials
report       results as JSON and as a table (`jaxgrasp sim`)
"""
