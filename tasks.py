"""tasks: a PyBullet tabletop suite standing in for RLBench (the paper's ten tasks of Table 1
and the six HiveFormer tasks of Table 2).

A Franka Panda (from `pybullet_data`, drawn with its collision meshes) in front of a table, a
front RGB-D camera and M supervision cameras (each an `sgf.Camera`), sixteen tasks built from
primitive shapes with language variations, scripted expert keyframe demos, success checks,
failure injection (grasp slip, pose noise, disturbances) and Colosseum-style visual perturbations.

Read it top to bottom: constants, the API (make, Action, step_failed), the URDF builder, the
robot, the environment (its parts: scene, arm, hand, cameras, failure injection, perturbations;
then _Env's reset and step), the ten tasks, Table 2's six, demo generation, the worker processes.

    env = tasks.make("stack_blocks")
    obs = env.reset(seed=0)
    for action in env.expert():
        obs, info = env.step(action)
    env.success()  # True

Adding a task: subclass Task (StackBlocks is a complete example) with a `name`, `n_variations`,
`max_steps`, `templates(variation)` (the instructions), `build(env, rng, variation)` (add bodies
with env.add, each link with a semantic class, return the instruction), `success(env)` and
`expert(env)` (yield Actions read from the live state, so that the plan goes on after a
rollback); add the class to TASKS and its name to a tuple of names (a new one, so that the two
below keep their meaning), and run `pytest tests/test_tasks.py`. Frozen by the committed
reference weights: TASK_NAMES and its order, SEMANTIC_CLASSES (ids are indices; only append),
and the instruction vocabulary of Table 1's tasks (sgf.Vocabulary); changing them means training
again.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import multiprocessing
import os
import queue
import shutil
import signal
import string
import struct
import sys
import tempfile
import time
import zipfile
import zlib
from typing import Iterator, NamedTuple

import numpy as np
import torch

import sgf

# ----------------------------------------------------------------------------------------------
# Constants: names, layout, control
# ----------------------------------------------------------------------------------------------

TASK_NAMES = ("close_jar", "open_drawer", "sweep_to_dustpan", "meat_off_grill", "turn_tap",
              "slide_block_to_target", "put_item_in_drawer", "reach_and_drag", "push_buttons",
              "stack_blocks")
# HiveFormer's six, Table 2; TASK_NAMES stays Table 1's ten (a trained reference depends on it)
TABLE2_TASK_NAMES = ("basketball_in_hoop", "change_clock", "phone_on_base", "put_rubbish_in_bin", "stack_wine",
                     "turn_oven_on")
CATEGORIES = {  # the paper's Table 1 groups
    "close_jar": "Screw", "open_drawer": "Occlusion", "sweep_to_dustpan": "Tools",
    "meat_off_grill": "Planning", "turn_tap": "Motion", "slide_block_to_target": "Tools",
    "put_item_in_drawer": "Long", "reach_and_drag": "Tools", "push_buttons": "Planning",
    "stack_blocks": "Long",
}
PERTURBATIONS = ("light_color", "object_color", "object_texture", "table_color")  # Colosseum
SPLIT_SEEDS = {"train": 0, "val": 100_000, "test": 200_000}  # episode i of split s: seed s + i
SEMANTIC_CLASSES = ("background", "table", "robot", "block", "target", "drawer", "handle", "jar",
                    "lid", "tap", "button", "broom", "dustpan", "dirt", "meat", "grill", "stick",
                    "item", "cabinet",
                    # Table 2's objects, appended so that the ids above keep their meaning; each
                    # new task reuses "handle", "target" and "item" where they fit
                    "ball", "hoop", "clock", "phone", "bin", "bottle", "rack", "oven")

# The table top is the plane z = 0 and the robot's base stands on it at the origin. The workspace
# is a 0.64 m cube (32^3 voxels of 2 cm) in front of the robot; zmin sits half a voxel below the
# table so the table surface fills the bottom voxel layer.
WORKSPACE_BOUNDS = ((0.10, -0.32, -0.01), (0.74, 0.32, 0.63))
TABLE_SIZE = (1.4, 1.2, 0.05)  # m; x from -0.3 so the robot's base stands on it
TABLE_COLOR = (0.62, 0.52, 0.42, 1.0)

COLORS = sgf.PALETTE  # RLBench's 20 colour names and values
COLOR_NAMES = tuple(COLORS)
GREY = (0.55, 0.55, 0.58, 1.0)
DARK = (0.2, 0.2, 0.22, 1.0)

# Cameras. The front camera faces the robot across the table, as RLBench's front camera does.
FRONT_EYE, FRONT_TARGET = (1.0, 0.0, 0.55), (0.42, 0.0, 0.04)
FOV_DEG = 50.0  # vertical; at 64x64 about 1.2 cm per pixel at the workspace centre
NEAR, FAR = 0.05, 3.0  # m, the OpenGL clip planes
# Supervision cameras on an arc in front of the robot (behind it the arm hides the table).
SUPERVISION_RADIUS, SUPERVISION_HEIGHTS = 0.7, (0.45, 0.7)  # m; heights alternate
SUPERVISION_ARC = math.radians(160.0)  # spread of their azimuths around +x
WORKSPACE_CENTRE = (0.42, 0.0, 0.05)
LIGHT_DIRECTION = (0.6, 0.3, 1.0)
LIGHT_COLOR = (1.0, 1.0, 1.0)

# Robot. The end-effector frame is the Panda's `panda_grasptarget`: between the fingertips, z
# pointing out of the hand; the fingers open along its y axis.
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
EE_LINK = 11
HOME_JOINTS = (0.0, -0.5, 0.0, -2.4, 0.0, 1.9, math.pi / 4)  # gripper down, ~0.4 m above the table
ARM_FORCE = 240.0  # N m, stiffer than the real arm so carried tools do not sag
FINGER_OPEN, FINGER_FORCE = 0.04, 40.0  # m per finger (the URDF limit), N
FINGERTIP_BELOW_EE = 0.0126  # m: the fingertips reach this far below the end-effector frame (measured)
SAFE_Z = 0.26  # m: avoid_collisions moves rise to this height (above every fixture and a carried block) first
VERTICAL_MOVE_TOLERANCE = 0.01  # m sideways: a move straight up or down has nothing to cross over
VERTICAL_MOVE_ANGLE = math.radians(5.0)  # ... if it does not turn the hand either
PREGRASP_RISE = 0.05  # m: the open hand stops this far above a grasp pose, clear of the object's top
WAYPOINT_STEP = 0.02  # m between IK waypoints on a straight line (DESIGN.md)
FREE_WAYPOINT_STEP = 0.05  # m: rising to and crossing at SAFE_Z, where nothing is in the way
IK_REFINEMENTS = 2  # IK calls per waypoint, each seeded with the last solution
IK_ITERATIONS = 50  # per call (PyBullet stops early; two calls of 50 reach ~1 mm, measured)
ARRIVED_ERROR, ARRIVED_SPEED = 0.01, 0.05  # rad, rad/s: the joint-space "arrived" test
WAYPOINT_MAX_SUBSTEPS = 12  # 240 Hz steps allowed per intermediate waypoint
FINAL_MAX_SUBSTEPS = 240  # 1 s to settle at the key pose
REACH_TOLERANCE = 0.02  # m: a key pose further than this from the commanded one failed
REACH_ANGLE_TOLERANCE = math.radians(10.0)
SETTLE_MIN, SETTLE_MAX = 12, 120  # 240 Hz steps waited for the scene to come to rest
SETTLE_SPEED = 0.01  # m/s
ACTION_MARGIN = 0.1  # m: a commanded position this far outside WORKSPACE_BOUNDS is refused

# Failure injection
DISTURBANCE_RANGE = (0.02, 0.04)  # m: an object is nudged this far in a random direction
MOVE_SLIP_FRACTION = (0.05, 0.25)  # a held object drops this far into a move: near where it was
EXPERT_PROBE_STEPS = 20  # key poses the expert may take to finish from a saved state (its plans take 2-12)


# ----------------------------------------------------------------------------------------------
# The API: make(name) -> an env (class _Env below: reset, step, success, expert), the Action it
# steps with, the key-pose budget, and the simulator's truth on a step (step_failed, INJECTED_FAILURES)
# ----------------------------------------------------------------------------------------------

class Action(NamedTuple):
    """A PerAct next-best key pose: where the gripper goes, then whether it is open."""
    position: tuple  # xyz in metres, world frame
    quaternion: tuple  # (w, x, y, z) of the end-effector frame
    gripper_open: bool
    avoid_collisions: bool  # True: rise to SAFE_Z, cross over, descend; False: straight line


TASK_SPECS = {"all": TASK_NAMES, "": TASK_NAMES, "table2": TABLE2_TASK_NAMES,
              "all16": TASK_NAMES + TABLE2_TASK_NAMES}  # what a --tasks value may name besides a list


def _check_task(name: str) -> None:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASK_NAMES + TABLE2_TASK_NAMES)}")


def resolve_tasks(spec: str) -> list:
    """The task names a --tasks value stands for: 'all' or '' -> Table 1's ten, 'table2' -> Table
    2's six, 'all16' -> all sixteen, else a comma-separated list of names (ValueError lists the
    valid specs and names)."""
    spec = spec.strip()
    if spec in TASK_SPECS:
        return list(TASK_SPECS[spec])
    names = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [n for n in names if n not in TASKS]
    if unknown or not names:
        raise ValueError(f"unknown task(s) {', '.join(unknown) or repr(spec)}; valid: all, table2, all16 or "
                         f"comma-separated names of {', '.join(TASK_NAMES + TABLE2_TASK_NAMES)}")
    return names


def make(name: str, *, image_size: int = 64, n_views: int = 4, gui: bool = False, slip_prob: float = 0.0,
         pose_noise: float = 0.0, disturbance_prob: float = 0.0, max_steps: int | None = None) -> _Env:
    """An environment for task `name` (call reset(seed) before stepping).

    slip_prob: probability that a grasp does not hold, and that a held object drops during a move.
    pose_noise: std (m) of Gaussian noise added to every commanded position.
    disturbance_prob: probability that a task object is nudged 2-4 cm after a step."""
    _check_task(name)
    return _Env(TASKS[name](), image_size=image_size, n_views=n_views, gui=gui, slip_prob=slip_prob,
                pose_noise=pose_noise, disturbance_prob=disturbance_prob, max_steps=max_steps)


def key_pose_budget(factor: float, expert_key_poses: int) -> int:
    """The key poses an episode may execute (its rollbacks included): `factor` x those of the clean
    expert's plan, rounded up, at least one."""
    return max(1, int(math.ceil(factor * expert_key_poses)))


POSE_NOISE_FAILURE = 0.01  # m: pose noise larger than this counts as an execution failure
INJECTED_FAILURES = {"slip_prob": 0.3, "disturbance_prob": 0.1}  # the injected protocol of evaluate.py and phase 3


def step_failed(info: dict) -> bool:
    """The simulator's truth about one step (env.step's info): it had an injected slip or
    disturbance or pose noise above POSE_NOISE_FAILURE, or it ran with a hand that had lost its
    object."""
    events = info.get("events", [])
    return bool(info.get("grasp_lost")) or any(e.get("type") in ("slip", "disturbance") for e in events) or any(
        e.get("type") == "pose_noise" and float(np.linalg.norm(e.get("offset", 0.0))) > POSE_NOISE_FAILURE
        for e in events)


# ----------------------------------------------------------------------------------------------
# Poses and cameras: quaternions, PyBullet's camera matrices, the hand's yaw
# ----------------------------------------------------------------------------------------------

def top_down(yaw: float) -> tuple:
    """(w, x, y, z) of the gripper pointing straight down, turned by `yaw` radians about world z.

    The gripper frame is Rz(yaw) Rx(pi): its closing axis is (sin yaw, -cos yaw, 0) in the world.
    """
    c, s = math.cos(yaw / 2), math.sin(yaw / 2)
    return (0.0, c, s, 0.0)  # Rz(yaw) * Rx(pi) = (c, 0, 0, s) * (0, 1, 0, 0)


def _xyzw(q_wxyz) -> tuple:
    w, x, y, z = q_wxyz
    return (x, y, z, w)


def _wxyz(q_xyzw) -> tuple:
    x, y, z, w = q_xyzw
    return (w, x, y, z)


# PyBullet's OpenGL cameras as sgf.Camera (OpenCV), and its depth buffer in metres ----------------

def camera_from_pybullet(view_matrix, projection_matrix, width: int, height: int,
                  dtype=torch.float32) -> sgf.Camera:
    """A camera that reproduces PyBullet's ER_TINY_RENDERER image for these matrices.

    PyBullet gives OpenGL matrices as 16 floats in column-major order. OpenGL's camera looks
    down -z with y up; OpenCV's looks down +z with y down, so world_to_camera = diag(1,-1,-1,1)
    @ view. The tiny renderer samples column c at x_ndc = 2c/W - 1 and row r (top = 0) at
    y_ndc = 2(H-1-r)/H - 1 (measured), not at pixel centres; matching that with pixel centres
    at (c+.5, r+.5) puts the principal point at (W/2 + 1/2, H/2 - 1/2).
    """
    view = torch.tensor(view_matrix, dtype=torch.float64).reshape(4, 4).T  # column-major
    proj = torch.tensor(projection_matrix, dtype=torch.float64).reshape(4, 4).T
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    fx = proj[0, 0] * width / 2
    fy = proj[1, 1] * height / 2
    K = torch.tensor([[fx, 0.0, width / 2 + 0.5], [0.0, fy, height / 2 - 0.5], [0.0, 0.0, 1.0]],
                     dtype=torch.float64)
    return sgf.Camera(K=K.to(dtype), world_to_camera=(flip @ view).to(dtype), width=width, height=height)


def pybullet_depth_to_metric(depth_buffer: torch.Tensor, projection_matrix) -> torch.Tensor:
    """PyBullet's non-linear [0,1] depth buffer [H,W] -> camera z in metres [H,W]."""
    proj = torch.tensor(projection_matrix, dtype=torch.float64).reshape(4, 4).T
    near = proj[2, 3] / (proj[2, 2] - 1)  # OpenGL perspective matrix entries
    far = proj[2, 3] / (proj[2, 2] + 1)
    d = depth_buffer.to(torch.float64)
    z = far * near / (far - (far - near) * d)
    return z.to(depth_buffer.dtype if depth_buffer.is_floating_point() else torch.float32)


def _half_turn(yaw: float) -> float:
    """The gripper is symmetric under a half turn: wrap a yaw into [-pi/2, pi/2)."""
    return (yaw + math.pi / 2) % math.pi - math.pi / 2


def _quarter_turn(yaw: float) -> float:
    """Boxes are symmetric under quarter turns: wrap a yaw into [-pi/4, pi/4)."""
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def _closing_yaw(direction_xy) -> float:
    """The gripper yaw whose closing axis is parallel to `direction_xy` (wrapped to a half turn)."""
    dx, dy = direction_xy
    return _half_turn(math.atan2(dx, -dy))


def _ee_yaw(env) -> float:
    """The yaw of the (top-down) hand now: top_down(yaw) has its y axis at (sin yaw, -cos yaw)."""
    R = np.array(env.p.getMatrixFromQuaternion(env.robot.ee_pose()[1])).reshape(3, 3)
    return math.atan2(R[0, 1], -R[1, 1])


def _hand_at(env, position, yaw: float, gripper_open: bool) -> bool:
    """The hand already stands at the key pose (position, top_down(yaw), gripper_open), as step()
    judges a key pose reached: a plan made after a rollback skips it instead of spending the budget."""
    pos, orn = env.robot.ee_pose()
    turn = 2 * math.acos(min(1.0, abs(float(np.dot(orn, _xyzw(top_down(yaw)))))))
    return (env.robot.gripper_open == gripper_open and turn < REACH_ANGLE_TOLERANCE
            and float(np.linalg.norm(pos - np.asarray(position))) < REACH_TOLERANCE)


# ----------------------------------------------------------------------------------------------
# URDF builder: every task object is a small URDF (joint limits must live in the joint itself)
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass
class Shape:
    kind: str  # "box" (size = full extents xyz), "cylinder" (size = (radius, length)) or "sphere" ((radius,))
    size: tuple
    xyz: tuple = (0.0, 0.0, 0.0)
    rgba: tuple = GREY
    collide: bool = True  # False: drawn only (a dustpan's floor must not trip the dirt)


@dataclasses.dataclass
class Link:
    name: str
    shapes: list
    mass: float  # kg; 0 on a base makes it static
    semantic: str
    joint: str = "fixed"  # joint to the parent: fixed / prismatic / revolute
    parent: str = "base"
    origin: tuple = (0.0, 0.0, 0.0)  # joint origin in the parent frame
    axis: tuple = (0.0, 0.0, 1.0)
    limits: tuple = (0.0, 0.0)


def _geometry(shape: Shape) -> str:
    if shape.kind == "box":
        return '<box size="%.5f %.5f %.5f"/>' % tuple(shape.size)
    if shape.kind == "sphere":
        return '<sphere radius="%.5f"/>' % tuple(shape.size)
    return '<cylinder radius="%.5f" length="%.5f"/>' % tuple(shape.size)


def _inertia(shapes, mass: float) -> str:
    """Diagonal inertia of a solid box spanning the shapes' bounding box (good enough here)."""
    lo = np.min([np.array(s.xyz) - _half_extents(s) for s in shapes], 0)
    hi = np.max([np.array(s.xyz) + _half_extents(s) for s in shapes], 0)
    a, b, c = np.maximum(hi - lo, 1e-3)
    m = max(mass, 1e-3)
    return ('<inertia ixx="%.3g" iyy="%.3g" izz="%.3g" ixy="0" ixz="0" iyz="0"/>'
            % (m / 12 * (b * b + c * c), m / 12 * (a * a + c * c), m / 12 * (a * a + b * b)))


def _half_extents(shape: Shape) -> np.ndarray:
    if shape.kind == "box":
        return np.array(shape.size) / 2
    if shape.kind == "sphere":
        return np.full(3, shape.size[0])
    r, h = shape.size
    return np.array([r, r, h / 2])


def build_urdf(name: str, links: list) -> str:
    """URDF text for a tree of links; the first link is the base. Each link's inertial frame is
    its link frame, so PyBullet's base position is the URDF origin."""
    out = ['<robot name="%s">' % name]
    for li, link in enumerate(links):
        out.append('<link name="%s"><inertial><origin xyz="0 0 0"/><mass value="%g"/>%s</inertial>'
                   % (link.name, link.mass, _inertia(link.shapes, link.mass)))
        for si, s in enumerate(link.shapes):
            origin = '<origin xyz="%.5f %.5f %.5f"/>' % tuple(s.xyz)
            out.append('<visual>%s<geometry>%s</geometry><material name="m%d_%d"><color rgba="%.4f %.4f %.4f %.4f"/>'
                       '</material></visual>' % (origin, _geometry(s), li, si, *s.rgba))
            if s.collide:
                out.append('<collision>%s<geometry>%s</geometry></collision>' % (origin, _geometry(s)))
        out.append("</link>")
        if li > 0:
            out.append('<joint name="%s_joint" type="%s"><parent link="%s"/><child link="%s"/>'
                       '<origin xyz="%.5f %.5f %.5f"/><axis xyz="%g %g %g"/>'
                       % (link.name, link.joint, link.parent, link.name, *link.origin, *link.axis))
            if link.joint != "fixed":
                out.append('<limit lower="%.5f" upper="%.5f" effort="100" velocity="10"/>' % link.limits)
            out.append("</joint>")
    out.append("</robot>")
    return "\n".join(out)


def _panda_urdf_text() -> str:
    """pybullet_data's panda.urdf drawn with its collision meshes (its visual meshes cost ~10x
    the render time) and with the base's inertial offset removed: PyBullet's IK solves for the
    base's inertial frame, so a 5 cm offset there shifts every IK solution by 5 cm (measured)."""
    import pybullet_data
    root = os.path.join(pybullet_data.getDataPath(), "franka_panda")
    text = open(os.path.join(root, "panda.urdf")).read()
    text = text.replace("package://meshes/visual/", os.path.join(root, "meshes", "collision") + "/")
    text = text.replace("package://meshes/", os.path.join(root, "meshes") + "/")
    return text.replace('<origin rpy="0 0 0" xyz="0 0 0.05"/>', '<origin rpy="0 0 0" xyz="0 0 0"/>', 1)


# ----------------------------------------------------------------------------------------------
# The robot: straight-line Cartesian moves through IK waypoints, a gear-coupled gripper
# ----------------------------------------------------------------------------------------------

class Robot:
    """The Panda in one PyBullet client; grasping attaches the object with a fixed constraint, as
    RLBench's gripper parents a grasped object to itself."""

    def __init__(self, client, urdf_path: str):
        self.p = client
        self.id = client.loadURDF(urdf_path, (0.0, 0.0, 0.0), useFixedBase=True)
        for j, q in zip(ARM_JOINTS, HOME_JOINTS):
            client.resetJointState(self.id, j, q)
        for j in FINGER_JOINTS:
            client.resetJointState(self.id, j, FINGER_OPEN)
            client.changeDynamics(self.id, j, lateralFriction=1.0)
        # PyBullet ignores URDF <mimic>: a gear constraint keeps the fingers symmetric
        gear = client.createConstraint(self.id, FINGER_JOINTS[0], self.id, FINGER_JOINTS[1],
                                       client.JOINT_GEAR, (1, 0, 0), (0, 0, 0), (0, 0, 0))
        client.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50)
        info = [client.getJointInfo(self.id, j) for j in range(client.getNumJoints(self.id))]
        self.movable = [j for j, i in enumerate(info) if i[2] != client.JOINT_FIXED]  # IK order
        self.lower = [info[j][8] for j in self.movable]
        self.upper = [info[j][9] for j in self.movable]
        self.gripper_open = True
        self.held = None  # (body id, constraint id) of the attached object
        self.arm_target, self.finger_target = None, None  # the motors' last targets (a snapshot re-applies them)
        self.hold_targets(list(HOME_JOINTS))
        self.set_fingers(FINGER_OPEN)

    # state ------------------------------------------------------------------------------------
    def joints(self) -> np.ndarray:
        return np.array([s[0] for s in self.p.getJointStates(self.id, self.movable)])

    def arm_speed(self) -> float:
        return max(abs(s[1]) for s in self.p.getJointStates(self.id, ARM_JOINTS))

    def fingers(self) -> np.ndarray:
        return np.array([s[0] for s in self.p.getJointStates(self.id, FINGER_JOINTS)])

    def ee_pose(self):
        """(position [3], quaternion (x,y,z,w)) of the end-effector frame."""
        s = self.p.getLinkState(self.id, EE_LINK, computeForwardKinematics=True)
        return np.array(s[4]), s[5]

    # control ----------------------------------------------------------------------------------
    def hold_targets(self, arm_q) -> None:
        self.arm_target = list(arm_q)[:7]
        self.p.setJointMotorControlArray(self.id, ARM_JOINTS, self.p.POSITION_CONTROL,
                                         targetPositions=list(arm_q)[:7], forces=[ARM_FORCE] * 7)

    def set_fingers(self, width: float) -> None:
        self.finger_target = width
        self.p.setJointMotorControlArray(self.id, FINGER_JOINTS, self.p.POSITION_CONTROL,
                                         targetPositions=[width, width], forces=[FINGER_FORCE] * 2)

    def ik(self, position, orientation_xyzw, seed=None) -> np.ndarray:
        """Joint positions [9] for an end-effector pose, refined from `seed` (the last waypoint's
        solution). The first waypoint of a line starts from HOME_JOINTS with more iterations:
        seeded from the current joints instead, the 7-DoF arm drifts over an episode towards its
        joint limits, where low poses near the base become unreachable (measured)."""
        q = list(HOME_JOINTS) + [FINGER_OPEN] * 2 if seed is None else list(seed)
        for _ in range(IK_REFINEMENTS):
            q = self.p.calculateInverseKinematics(self.id, EE_LINK, list(position), list(orientation_xyzw),
                                                  currentPositions=q,
                                                  maxNumIterations=IK_ITERATIONS * (4 if seed is None else 1),
                                                  residualThreshold=1e-6)
        q = np.clip(np.array(q), self.lower, self.upper)
        return q


# ----------------------------------------------------------------------------------------------
# The environment: one part per concern (scene, arm, hand, cameras, failures, perturbations), then
# _Env, which owns the state they share and runs an episode (reset, step)
# ----------------------------------------------------------------------------------------------

class _Scene:
    """Building the world: reset builds the table and the robot, the tasks the rest with `add`.
    Every body is loaded from a URDF that build_urdf writes into the env's temporary folder, and
    recorded for segmentation, grasping, disturbance and recolouring. Uses the env's p, _tmpdir
    and _panda_path."""

    def _write(self, name: str, text: str) -> str:
        self._urdf_count += 1
        path = os.path.join(self._tmpdir, f"{name}_{self._urdf_count}.urdf")
        with open(path, "w") as f:
            f.write(text)
        return path

    def _table_and_robot(self) -> None:
        """An empty world with gravity, the table and the Panda at home; the body records reset."""
        p = self.p
        p.resetSimulation()
        p.setGravity(0, 0, -9.81)
        self.bodies, self._semantic, self._recolorable = {}, {}, []
        self.graspable, self.disturbable, self._free = [], [], []
        tx, ty, tz = TABLE_SIZE
        self.add("table", [Link("base", [Shape("box", TABLE_SIZE, rgba=TABLE_COLOR)], 0.0, "table")],
                 (tx / 2 - 0.3, 0.0, -tz / 2), fixed=True, disturbable=False, recolorable=False)
        self.robot = Robot(p, self._panda_path)
        for j in range(-1, p.getNumJoints(self.robot.id)):
            self._semantic[(self.robot.id, j)] = SEMANTIC_CLASSES.index("robot")

    def add(self, name: str, links: list, position, yaw: float = 0.0, *, fixed: bool = False,
            graspable: bool = False, disturbable: bool | None = None, recolorable: bool = True) -> int:
        """Load a URDF built from `links` at `position` turned by `yaw`; returns the body id.

        disturbable: the disturbance may nudge it (default: free bodies only).
        recolorable: the object's colour is not part of the instruction, so the object_color and
        object_texture perturbations may change it."""
        path = self._write(name, build_urdf(name, links))
        body = self.p.loadURDF(path, list(position), self.p.getQuaternionFromEuler((0, 0, yaw)),
                               useFixedBase=fixed)
        self.bodies[name] = body
        names = {self.p.getJointInfo(body, j)[12].decode(): j for j in range(self.p.getNumJoints(body))}
        for link in links:
            index = -1 if link is links[0] else names[link.name]
            self._semantic[(body, index)] = SEMANTIC_CLASSES.index(link.semantic)
            if recolorable:
                self._recolorable.append((body, index))
            self.p.changeDynamics(body, index, lateralFriction=0.8)
        for j in range(self.p.getNumJoints(body)):  # joints start free: tasks add their friction
            self.p.setJointMotorControl2(body, j, self.p.VELOCITY_CONTROL, targetVelocity=0, force=0)
        if graspable:
            self.graspable.append(body)
        if not fixed:
            self._free.append(body)
        if (not fixed) if disturbable is None else disturbable:
            self.disturbable.append(body)
        return body

    def joint_friction(self, body: int, joint: int, force: float) -> None:
        """A velocity motor with target 0 and a small force acts as joint friction."""
        self.p.setJointMotorControl2(body, joint, self.p.VELOCITY_CONTROL, targetVelocity=0, force=force)


class _SceneQueries:
    """Where things are, for the tasks' plans and success checks and for the failures: body and link
    positions, yaws, frames, tilts, joint positions, what the hand holds. Uses the env's p, robot
    and bodies."""

    def link(self, body: int, name: str) -> int:
        for j in range(self.p.getNumJoints(body)):
            if self.p.getJointInfo(body, j)[12].decode() == name:
                return j
        raise KeyError(name)

    def _name(self, body: int) -> str:
        return next((n for n, b in self.bodies.items() if b == body), str(body))

    def position(self, body: int, link: int = -1) -> np.ndarray:
        if link < 0:
            return np.array(self.p.getBasePositionAndOrientation(body)[0])
        return np.array(self.p.getLinkState(body, link, computeForwardKinematics=True)[4])

    def yaw(self, body: int, link: int = -1) -> float:
        q = (self.p.getBasePositionAndOrientation(body)[1] if link < 0
             else self.p.getLinkState(body, link, computeForwardKinematics=True)[5])
        return self.p.getEulerFromQuaternion(q)[2]

    def to_local(self, body: int, point, link: int = -1) -> np.ndarray:
        """A world point in the frame of `body` (or one of its links)."""
        if link < 0:
            pos, orn = self.p.getBasePositionAndOrientation(body)
        else:
            pos, orn = self.p.getLinkState(body, link, computeForwardKinematics=True)[4:6]
        inv_pos, inv_orn = self.p.invertTransform(pos, orn)
        return np.array(self.p.multiplyTransforms(inv_pos, inv_orn, list(point), (0, 0, 0, 1))[0])

    def tilt(self, body: int) -> float:
        """Angle in radians between the body's z axis and world z."""
        R = np.array(self.p.getMatrixFromQuaternion(self.p.getBasePositionAndOrientation(body)[1])).reshape(3, 3)
        return float(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))

    def joint_position(self, body: int, joint: int) -> float:
        return self.p.getJointState(body, joint)[0]

    def held(self) -> int | None:
        return None if self.robot.held is None else self.robot.held[0]

    def ee_position(self) -> np.ndarray:
        return self.robot.ee_pose()[0]


class _Motion:
    """Moving the arm: 240 Hz substeps (each calls the task's on_substep), straight Cartesian lines
    through IK waypoints, the path of a key pose (straight, or over SAFE_Z), settling. Uses the
    env's p, robot, task and _free; _line calls _slip when the plan says so."""

    def _substep(self) -> None:
        self.p.stepSimulation()
        self.task.on_substep(self)

    def _settle(self) -> None:
        """Step until every free body has come to rest (at least SETTLE_MIN steps)."""
        for i in range(SETTLE_MAX):
            self._substep()
            if i >= SETTLE_MIN and all(np.linalg.norm(self.p.getBaseVelocity(b)[0]) < SETTLE_SPEED for b in self._free):
                return

    def _path(self, position, orn_xyzw, avoid_collisions: bool):
        """Segments (position, orientation, waypoint step) of a move: straight, or up to SAFE_Z,
        across, down. A move straight up or down that keeps the hand's orientation (a grasp below
        its pre-grasp, a rollback from the grasp to the pre-grasp) has nothing to cross: straight."""
        start, start_orn = self.robot.ee_pose()
        sideways = float(np.linalg.norm(np.subtract(position[:2], start[:2])))
        turn = 2 * math.acos(min(1.0, abs(float(np.dot(start_orn, orn_xyzw)))))
        if not avoid_collisions or (sideways < VERTICAL_MOVE_TOLERANCE and turn < VERTICAL_MOVE_ANGLE):
            return [(position, orn_xyzw, WAYPOINT_STEP)]
        high = max(SAFE_Z, position[2])
        path = []
        if start[2] < high - 1e-3:
            path.append(((start[0], start[1], high), start_orn, FREE_WAYPOINT_STEP))
        path.append(((position[0], position[1], high), orn_xyzw, FREE_WAYPOINT_STEP))
        path.append((position, orn_xyzw, WAYPOINT_STEP))
        return path

    def _line(self, target_pos, target_orn, plan: dict, step: float = WAYPOINT_STEP) -> bool:
        """Move the end effector along a straight line (slerping orientation) through IK waypoints
        `step` apart; False if IK broke down. `plan` carries the slip schedule across segments."""
        robot = self.robot
        start_pos, start_orn = robot.ee_pose()
        dist = float(np.linalg.norm(np.asarray(target_pos) - start_pos))
        angle = 2 * math.acos(min(1.0, abs(float(np.dot(start_orn, target_orn)))))
        n = max(1, math.ceil(dist / step), math.ceil(angle / math.radians(10.0)))
        q = None
        for i in range(1, n + 1):
            t = i / n
            pos = start_pos + t * (np.asarray(target_pos) - start_pos)
            orn = self.p.getQuaternionSlerp(start_orn, target_orn, t)
            q = robot.ik(pos, orn, q)
            if not np.all(np.isfinite(q)):
                return False
            robot.hold_targets(q)
            for _ in range(WAYPOINT_MAX_SUBSTEPS):
                self._substep()
                if np.abs(robot.joints()[:7] - q[:7]).max() < 2 * ARRIVED_ERROR:
                    break
            plan["done"] += 1
            if plan["slip_at"] is not None and plan["done"] >= plan["slip_at"] and robot.held is not None:
                plan["events"].append({"type": "slip", "phase": "move", "body": self._name(robot.held[0])})
                self._slip()
                plan["slip_at"] = None
        for _ in range(FINAL_MAX_SUBSTEPS):  # the joint-space "arrived" test at the key pose
            self._substep()
            if np.abs(robot.joints()[:7] - q[:7]).max() < ARRIVED_ERROR and robot.arm_speed() < ARRIVED_SPEED:
                break
        return True


class _Gripper:
    """Closing and opening the hand: a grasp attaches what both fingers touch with a fixed
    constraint, as RLBench parents a grasped object to the gripper. Uses the env's p, robot and
    graspable; _close_gripper may call _slip."""

    def _wait_fingers(self) -> None:
        for i in range(120):
            self._substep()
            if i >= 10 and max(abs(s[1]) for s in self.p.getJointStates(self.robot.id, FINGER_JOINTS)) < 0.005:
                break

    def _close_gripper(self, events: list) -> None:
        robot = self.robot
        robot.gripper_open = False
        robot.set_fingers(0.0)
        self._wait_fingers()
        for body in self.graspable:  # held = touched by both fingers
            if all(self.p.getContactPoints(robot.id, body, linkIndexA=f) for f in FINGER_JOINTS):
                self._attach(body)
                if self.slip_prob > 0 and self._inject_rng.random() < self.slip_prob:
                    events.append({"type": "slip", "phase": "grasp", "body": self._name(body)})
                    self._slip()
                break

    def _attach(self, body: int, frame=None) -> None:
        """Fix body to the hand where it is now, or at `frame` (its pose in the hand's frame, as a
        snapshot saved it)."""
        if frame is None:
            ee_pos, ee_orn = self.p.getLinkState(self.robot.id, EE_LINK, computeForwardKinematics=True)[4:6]
            obj_pos, obj_orn = self.p.getBasePositionAndOrientation(body)
            inv_pos, inv_orn = self.p.invertTransform(ee_pos, ee_orn)
            frame = self.p.multiplyTransforms(inv_pos, inv_orn, obj_pos, obj_orn)
        rel_pos, rel_orn = frame
        cid = self.p.createConstraint(self.robot.id, EE_LINK, body, -1, self.p.JOINT_FIXED, (0, 0, 0),
                                      rel_pos, (0, 0, 0), rel_orn, (0, 0, 0, 1))
        self.p.changeConstraint(cid, maxForce=500)
        self.robot.held = (body, cid)
        self.grasp_lost = False

    def _release(self) -> None:
        """Detach whatever is held and open the fingers."""
        self._detach()
        self.robot.gripper_open = True
        self.robot.set_fingers(FINGER_OPEN)
        self.grasp_lost = False

    def _detach(self) -> None:
        if self.robot.held is not None:
            self.p.removeConstraint(self.robot.held[1])
            self.robot.held = None


class _Observation:
    """The cameras and what they see: the front camera then the supervision ring, rendered by
    PyBullet's tiny renderer as RGB, metric depth and semantic classes, with the hand's state. Uses
    the env's p, robot, image_size, n_views, _light_color and _seg_lut."""

    def _camera_matrices(self):
        """OpenGL (view, projection) of the front camera then the supervision ring."""
        proj = self.p.computeProjectionMatrixFOV(FOV_DEG, 1.0, NEAR, FAR)
        views = [(self.p.computeViewMatrix(FRONT_EYE, FRONT_TARGET, (0, 0, 1)), proj)]
        cx, cy, cz = WORKSPACE_CENTRE
        for k in range(self.n_views):
            a = SUPERVISION_ARC * ((k + 0.5) / self.n_views - 0.5)
            eye = (cx + SUPERVISION_RADIUS * math.cos(a), cy + SUPERVISION_RADIUS * math.sin(a),
                   SUPERVISION_HEIGHTS[k % len(SUPERVISION_HEIGHTS)])
            views.append((self.p.computeViewMatrix(eye, WORKSPACE_CENTRE, (0, 0, 1)), proj))
        return views

    def render(self):
        """RGB uint8 [V,H,W,3], camera-z depth float32 [V,H,W], semantic ids int16 [V,H,W]."""
        self._require("render")
        H = W = self.image_size
        rgbs, depths, segs = [], [], []
        for view, proj in self._views:
            _, _, px, dbuf, sbuf = self.p.getCameraImage(
                W, H, view, proj, renderer=self.p.ER_TINY_RENDERER, shadow=0,
                flags=self.p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
                lightDirection=LIGHT_DIRECTION, lightColor=self._light_color)
            rgbs.append(np.asarray(px, np.uint8).reshape(H, W, 4)[..., :3])
            dbuf = torch.from_numpy(np.asarray(dbuf, np.float32).reshape(H, W))
            depths.append(pybullet_depth_to_metric(dbuf, proj).numpy())
            raw = np.asarray(sbuf, np.int64).reshape(H, W)
            if not segs:
                self.front_link_ids = raw  # [H,W] body + ((link + 1) << 24), -1 off every body
            values, inverse = np.unique(raw, return_inverse=True)
            classes = np.array([self._seg_lut.get(int(v), 0) for v in values], np.int16)
            segs.append(classes[inverse].reshape(H, W))
        return np.stack(rgbs), np.stack(depths).astype(np.float32), np.stack(segs)

    def link_frames(self) -> dict:
        """{segmentation id: [4,4] world pose} of every body link in the scene, robot included, keyed
        as the front camera's link ids (front_link_ids, written by the last render)."""
        self._require("link_frames")
        frames = {}
        for (body, link) in self._semantic:
            if link < 0:
                pos, orn = self.p.getBasePositionAndOrientation(body)
            else:
                pos, orn = self.p.getLinkState(body, link, computeForwardKinematics=True)[:2]
            T = np.eye(4)
            T[:3, :3] = np.asarray(self.p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            T[:3, 3] = pos
            frames[body + ((link + 1) << 24)] = T
        return frames

    def observe(self) -> dict:
        self._require("observe")
        rgb, depth, seg = self.render()
        points, keep = sgf.workspace_cloud(torch.from_numpy(depth[0]), self.cameras[0], WORKSPACE_BOUNDS)  # [H*W,3]
        colors = rgb[0].reshape(-1, 3)[keep.numpy()].astype(np.float32) / 255.0
        pos, orn = self.robot.ee_pose()
        return {
            "rgb": rgb, "depth": depth, "seg": seg,
            "points": points[keep].numpy().astype(np.float32), "colors": colors,
            "proprio": np.array([float(self.robot.gripper_open), *self.robot.fingers()], np.float32),
            "timestep": int(self.timestep),
            "gripper_pose": np.array([*pos, *_wxyz(orn)], np.float32),
            "instruction": self.instruction,
        }


class _FailureInjection:
    """Failures drawn from the env's _inject_rng (seeded per episode, so reproducible): Gaussian
    noise on a commanded position, a grasp that does not hold or a held object that drops mid-move
    (slip_prob), an object nudged after a step (disturbance_prob). Each one it injects is appended
    to the step's events."""

    def _pose_noise(self, position: np.ndarray, events: list) -> np.ndarray:
        """The commanded position [3] with Gaussian noise of std pose_noise added (if any)."""
        if self.pose_noise > 0:
            offset = self._inject_rng.normal(0.0, self.pose_noise, 3)
            position = position + offset
            events.append({"type": "pose_noise", "offset": offset.tolist()})
        return position

    def _move_slip_at(self, segments: list) -> int | None:
        """The waypoint of this move at which a held object slips, drawn with slip_prob; None if
        it does not slip (nothing held, or the draw says no)."""
        rng = self._inject_rng
        if self.robot.held is not None and self.slip_prob > 0 and rng.random() < self.slip_prob:
            start = self.robot.ee_pose()[0]
            waypoints = sum(np.linalg.norm(np.subtract(s[0], a)) / s[2] for s, a in
                            zip(segments, [start] + [s[0] for s in segments[:-1]]))
            return max(1, int(rng.uniform(*MOVE_SLIP_FRACTION) * waypoints))
        return None

    def _slip(self) -> None:
        """An injected slip: the object leaves the hand, which stays commanded closed (the
        controller believes it still holds it); the fingers spread so the object can fall."""
        self._detach()
        self.robot.set_fingers(FINGER_OPEN)
        self.grasp_lost = True

    def _disturb(self, events: list) -> None:
        held = self.held()
        candidates = [b for b in self.disturbable if b != held]
        if not candidates:
            return
        body = candidates[int(self._inject_rng.integers(len(candidates)))]
        angle = self._inject_rng.uniform(0, 2 * math.pi)
        r = self._inject_rng.uniform(*DISTURBANCE_RANGE)
        offset = [r * math.cos(angle), r * math.sin(angle), 0.0]
        pos, orn = self.p.getBasePositionAndOrientation(body)
        self.p.resetBasePositionAndOrientation(body, np.add(pos, offset).tolist(), orn)
        self.p.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0))
        events.append({"type": "disturbance", "body": self._name(body), "offset": offset})
        self._settle()


class _Perturbations:
    """Colosseum's visual perturbation factors, applied once after a task builds its scene; none of
    them touches geometry. Uses the env's p, bodies, _recolorable, _tmpdir and seed."""

    def _perturb(self, kind: str, rng: np.random.Generator) -> None:
        """Colosseum's perturbation factors; none of them touches geometry."""
        if kind == "light_color":
            self._light_color = tuple(rng.uniform(0.3, 1.0, 3))
        elif kind == "table_color":
            self.p.changeVisualShape(self.bodies["table"], -1, rgbaColor=(*rng.uniform(0.0, 1.0, 3), 1.0))
        elif kind == "object_color":
            for body, link in self._recolorable:
                self.p.changeVisualShape(body, link, rgbaColor=(*rng.uniform(0.0, 1.0, 3), 1.0))
        elif kind == "object_texture":
            texture = self.p.loadTexture(self._checker_texture(rng))
            for body, link in self._recolorable:
                self.p.changeVisualShape(body, link, textureUniqueId=texture, rgbaColor=(1, 1, 1, 1))

    def _checker_texture(self, rng: np.random.Generator) -> str:
        """A random two-colour checkerboard written as a PNG (write_png: no image library)."""
        cells = int(rng.integers(2, 6))
        a, b = rng.integers(0, 256, (2, 3), dtype=np.uint8)
        pattern = (np.indices((cells, cells)).sum(0) % 2).astype(bool)
        img = np.where(np.kron(pattern, np.ones((8, 8), bool))[..., None], a, b).astype(np.uint8)
        path = os.path.join(self._tmpdir, f"texture_{self.seed}.png")
        write_png(path, img)
        return path


class _Snapshots:
    """Saving the world and putting it back, for the policy-failure oracle (evaluate.py): would
    the scripted expert still finish from here? PyBullet's saveState keeps the bodies, joints and
    contacts but neither the motors' targets nor the constraints made or removed since, so those
    are re-applied by hand, with the Python-side state (the hand's belief, the task's latches).
    Uses the env's p, robot, task, timestep, grasp_lost and random streams."""

    def snapshot(self) -> dict:
        self._require("snapshot")
        robot = self.robot
        held = None
        if robot.held is not None:  # the object's pose in the hand's frame, to make the grasp again exactly
            info = self.p.getConstraintInfo(robot.held[1])
            held = (robot.held, (info[6], info[8]))  # the constraint's pivot and orientation in the parent
        return {"state": self.p.saveState(), "held": held, "gripper_open": robot.gripper_open,
                "arm_target": list(robot.arm_target), "finger_target": robot.finger_target,
                "timestep": self.timestep, "grasp_lost": self.grasp_lost,
                "task_state": copy.deepcopy(self.task.state), "inject_rng": copy.deepcopy(self._inject_rng)}

    def restore(self, snap: dict) -> None:
        """Put the world back as `snapshot` saw it; the snapshot stays usable."""
        self._require("restore")
        robot = self.robot
        saved = snap["held"][0] if snap["held"] is not None else None
        if robot.held is not None and robot.held != saved:
            self.p.removeConstraint(robot.held[1])
            robot.held = None
        self.p.restoreState(snap["state"])
        if saved is not None and robot.held != saved:
            self._attach(saved[0], frame=snap["held"][1])
            snap["held"] = (robot.held, snap["held"][1])  # the constraint's new id
        robot.gripper_open = snap["gripper_open"]
        robot.hold_targets(snap["arm_target"])
        robot.set_fingers(snap["finger_target"])
        self.timestep, self.grasp_lost = snap["timestep"], snap["grasp_lost"]
        self.task.state = copy.deepcopy(snap["task_state"])
        self._inject_rng = copy.deepcopy(snap["inject_rng"])

    def forget(self, snap: dict) -> None:
        """Free a snapshot's memory in the physics server."""
        self.p.removeState(snap["state"])

    def expert_probe(self, max_steps: int = EXPERT_PROBE_STEPS) -> dict:
        """What the scripted expert would do from the live state, tried and undone: 'finishes'
        (the task succeeds within max_steps key poses of its plan, no failures injected, no step
        budget), 'steps' (key poses it took) and 'first_grasps' (its first key pose closes the hand
        on an object). The world is put back afterwards."""
        snap = self.snapshot()
        injection = self.slip_prob, self.pose_noise, self.disturbance_prob, self.max_steps
        self.slip_prob, self.pose_noise, self.disturbance_prob, self.max_steps = 0.0, 0.0, 0.0, 10 ** 9
        try:
            plan, steps, first_grasps = self.expert(), 0, False
            while not self.success() and steps < max_steps:
                action = next(plan, None)
                if action is None:
                    break
                was_open = self.robot.gripper_open
                self._execute(action)
                if steps == 0:
                    first_grasps = bool(was_open and not action.gripper_open and self.robot.held is not None)
                steps += 1
            return {"finishes": self.success(), "steps": steps, "first_grasps": first_grasps}
        finally:
            self.slip_prob, self.pose_noise, self.disturbance_prob, self.max_steps = injection
            self.restore(snap)
            self.forget(snap)


def png_bytes(image: np.ndarray) -> bytes:
    """An [H,W,3] uint8 image as PNG bytes with the standard library only (zlib; one filter-0
    scanline a row). The one PNG encoder here: textures, and evaluate.py's figures (files and the
    panels embedded in its SVGs)."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w, _ = image.shape
    raw = b"".join(b"\x00" + image[r].tobytes() for r in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    return png + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")


def write_png(path: str, image: np.ndarray) -> None:
    """Write an [H,W,3] uint8 image as a PNG file (png_bytes)."""
    with open(path, "wb") as f:
        f.write(png_bytes(image))


@contextlib.contextmanager
def _stdout_silenced():
    """Send file descriptor 1 to /dev/null for a moment (C-level prints bypass sys.stdout)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _import_pybullet():
    """pybullet, imported without the "pybullet build time: ..." line its C module writes to
    stderr: once per worker process, it is noise between the progress lines."""
    if "pybullet" not in sys.modules:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 2)
                import pybullet  # noqa: F401
        finally:
            os.dup2(saved, 2)
            os.close(saved)
    return sys.modules["pybullet"]


class _Env(_Scene, _SceneQueries, _Motion, _Gripper, _Observation, _FailureInjection, _Perturbations,
           _Snapshots):
    """One PyBullet world running one task; built by `make`. The parts above do the work; this class
    holds the state they share (the client p, the robot, the body records, the episode's seed and
    random streams) and strings them into reset and step."""

    def __init__(self, task: "Task", *, image_size: int = 64, n_views: int = 4, gui: bool = False,
                 slip_prob: float = 0.0, pose_noise: float = 0.0, disturbance_prob: float = 0.0,
                 max_steps: int | None = None):
        pybullet = _import_pybullet()
        from pybullet_utils import bullet_client
        for name, value in (("slip_prob", slip_prob), ("disturbance_prob", disturbance_prob)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        if pose_noise < 0:
            raise ValueError(f"pose_noise must be >= 0, got {pose_noise}")
        if image_size <= 0 or n_views < 0:
            raise ValueError(f"image_size must be > 0 and n_views >= 0, got {image_size}, {n_views}")
        self.task = task
        self.name = task.name
        self.category = CATEGORIES.get(task.name)  # None for Table 2's tasks: the paper groups only Table 1's
        self.n_variations = task.n_variations
        self.image_size, self.n_views = int(image_size), int(n_views)
        self.slip_prob, self.pose_noise, self.disturbance_prob = slip_prob, pose_noise, disturbance_prob
        self.max_steps = task.max_steps if max_steps is None else int(max_steps)
        with _stdout_silenced():  # PyBullet's C code prints "argv[0]=" on every connect
            self.p = bullet_client.BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        self._tmpdir = tempfile.mkdtemp(prefix="sgf_tasks_")
        self._urdf_count = 0
        self._panda_path = self._write("panda", _panda_urdf_text())
        self._views = self._camera_matrices()
        self.cameras = [camera_from_pybullet(v, pr, self.image_size, self.image_size)
                        for v, pr in self._views]
        self.robot = None
        self.variation = None
        self.instruction = None

    # plumbing ---------------------------------------------------------------------------------
    def _require(self, call: str) -> None:
        """A clear error for a call the environment's life does not allow yet, or any more."""
        if self.p is None:
            raise RuntimeError(f"{call}(): the environment is closed; make a new one with tasks.make")
        if self.robot is None and call != "reset":
            raise RuntimeError(f"call reset() before {call}()")

    def close(self) -> None:
        if self.p is not None:
            self.p.disconnect()
            self.p = None
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # reset ------------------------------------------------------------------------------------
    def reset(self, seed: int, variation: int | None = None, perturbation: str | None = None) -> dict:
        """A fresh world for episode `seed`: same seed and options -> identical observation bytes."""
        self._require("reset")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        if perturbation is not None and perturbation not in PERTURBATIONS:
            raise ValueError(f"unknown perturbation {perturbation!r}; valid: {PERTURBATIONS}")
        seed = int(seed)
        if variation is None:  # its own stream, so choosing a variation never shifts the layout
            variation = int(np.random.default_rng([seed, 3]).integers(self.n_variations))
        if not 0 <= int(variation) < self.n_variations:
            raise ValueError(f"{self.name} has variations 0..{self.n_variations - 1}, got {variation}")
        self.variation, self.seed, self.perturbation = int(variation), seed, perturbation
        self._table_and_robot()
        self._light_color = LIGHT_COLOR
        self.task.state = {}
        self.instruction = self.task.build(self, np.random.default_rng([seed, 0]), self.variation)
        self._settle()
        if perturbation is not None:
            self._perturb(perturbation, np.random.default_rng([seed, 2]))
        self._inject_rng = np.random.default_rng([seed, 1])  # failure injection, reproducible
        self._seg_lut = {body + ((link + 1) << 24): cls for (body, link), cls in self._semantic.items()}
        self.timestep = 0
        self.grasp_lost = False
        return self.observe()

    # the step ---------------------------------------------------------------------------------
    def step(self, action) -> tuple:
        """Execute one key pose: move (straight, or via SAFE_Z when avoid_collisions), then open or
        close the gripper, wait for the scene to settle. Never raises on a bad action: it returns
        info['ok'] = False with the reason in info['error'] (a step before reset() or after close()
        is a RuntimeError)."""
        self._require("step")
        info = self._execute(action)
        return self.observe(), info

    def _execute(self, action) -> dict:
        """step() without the observation: the move, the hand, the settling; returns the info."""
        info = {"ok": False, "error": None, "events": [], "success": False, "timestep": self.timestep}
        position, quaternion, gripper_open, avoid, info["error"] = self._parse_action(action)
        if info["error"] is not None:
            return self._conclude(info)
        self.timestep += 1
        info["lost_at_start"] = self.grasp_lost
        events = info["events"]
        position = self._pose_noise(position, events)
        orn = _xyzw(quaternion / np.linalg.norm(quaternion))
        segments = self._path(position, orn, avoid)
        plan = {"done": 0, "slip_at": self._move_slip_at(segments), "events": events}
        if not gripper_open and self.grasp_lost:
            # after a slip the hand is closed on nothing: a closing key pose grasps afresh, so the
            # fingers open on the way (this is what makes "roll back and retry" possible)
            self.robot.gripper_open = True
            self.robot.set_fingers(FINGER_OPEN)
        for seg_pos, seg_orn, seg_step in segments:
            if not self._line(seg_pos, seg_orn, plan, seg_step):
                info["error"] = "unreachable: inverse kinematics failed"
                break
        if gripper_open and not self.robot.gripper_open:
            self._release()
            self._wait_fingers()
        elif not gripper_open and self.robot.gripper_open:
            self._close_gripper(events)
        self._settle()
        if self.disturbance_prob > 0 and self._inject_rng.random() < self.disturbance_prob:
            self._disturb(events)
        pos, now = self.robot.ee_pose()
        err = float(np.linalg.norm(pos - position))
        ang = 2 * math.acos(min(1.0, abs(float(np.dot(now, orn)))))
        if info["error"] is None and (err > REACH_TOLERANCE or ang > REACH_ANGLE_TOLERANCE):
            info["error"] = f"unreachable: key pose missed by {err:.3f} m, {math.degrees(ang):.1f} deg"
        info["ok"] = info["error"] is None
        info["position_error"] = err
        return self._conclude(info)

    def _parse_action(self, action) -> tuple:
        """(position [3], quaternion [4], gripper_open, avoid_collisions, error) of an action; error
        says why it cannot run (malformed, outside the workspace, episode over), else None."""
        try:
            position = np.asarray(action.position, np.float64).reshape(-1)
            quaternion = np.asarray(action.quaternion, np.float64).reshape(-1)
            gripper_open, avoid = bool(action.gripper_open), bool(action.avoid_collisions)
        except Exception as e:  # not an Action, or fields that are not numbers
            return None, None, None, None, f"malformed action: {e}"
        lo, hi = np.array(WORKSPACE_BOUNDS) + np.array([[-ACTION_MARGIN], [ACTION_MARGIN]])
        error = None
        if position.shape != (3,) or quaternion.shape != (4,):
            error = f"malformed action: position {position.shape}, quaternion {quaternion.shape}"
        elif not (np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion))):
            error = "malformed action: non-finite values"
        elif np.linalg.norm(quaternion) < 1e-6:
            error = "malformed action: zero quaternion"
        elif np.any(position < lo) or np.any(position > hi):
            error = f"unreachable: position {position.round(3).tolist()} is outside the workspace"
        elif self.timestep >= self.max_steps:
            error = f"episode over: max_steps={self.max_steps} reached"
        return position, quaternion, gripper_open, avoid, error

    def _conclude(self, info: dict) -> dict:
        # ground truth: during this step the hand believed it held what it had lost (a release at
        # the end of the step clears grasp_lost, but the step still carried nothing)
        lost_at_start = info.pop("lost_at_start", False)
        info["grasp_lost"] = bool((lost_at_start and self.robot.held is None) or self.grasp_lost)
        info["success"] = self.success()
        info["timestep"] = self.timestep
        info["done"] = info["success"] or self.timestep >= self.max_steps
        return info

    def success(self) -> bool:
        """The paper's reward 1.0: the task's goal condition holds and nothing is held."""
        self._require("success")
        return bool(self.task.success(self))

    def expert(self) -> Iterator[Action]:
        """Keyframe actions planned from the live simulator state, one at a time."""
        self._require("expert")
        return self.task.expert(self)


# ----------------------------------------------------------------------------------------------
# Tasks: each builds its scene, names its instruction, checks success and scripts an expert
# ----------------------------------------------------------------------------------------------

class Task:
    """Base class. `build` fills the world and returns the instruction; `expert` yields Actions,
    reading the live state before each one; `success` is the goal test."""
    name = ""
    n_variations = 1
    max_steps = 15  # keyframes an episode may take: 3x the expert's longest plan (evaluate.py's budget)

    def __init__(self):
        self.state = {}

    def templates(self, variation: int) -> list:
        raise NotImplementedError

    def build(self, env: _Env, rng: np.random.Generator, variation: int) -> str:
        raise NotImplementedError

    def success(self, env: _Env) -> bool:
        raise NotImplementedError

    def expert(self, env: _Env) -> Iterator[Action]:
        raise NotImplementedError

    def on_substep(self, env: _Env) -> None:
        """Called after every physics step (buttons latch their presses here)."""

    def instruction(self, rng: np.random.Generator, variation: int) -> str:
        options = self.templates(variation)
        return options[int(rng.integers(len(options)))]


def _sample_positions(rng, n: int, low, high, min_dist: float, fixed=()) -> list:
    """n xy positions in the box [low, high] at least min_dist apart (and from `fixed`)."""
    points = [np.asarray(f, float) for f in fixed]
    out = []
    for _ in range(n):
        for _ in range(1000):
            c = rng.uniform(low, high)
            if all(np.linalg.norm(c - q) >= min_dist for q in points):
                break
        points.append(c)
        out.append(c)
    return out


def _box_link(size, rgba, mass: float, semantic: str) -> Link:
    return Link("base", [Shape("box", size, rgba=rgba)], mass, semantic)


def _rgba(name: str) -> tuple:
    return (*COLORS[name], 1.0)


NUMBER_WORDS = {1: "one", 2: "two", 3: "three"}
BLOCK = 0.05  # m: the side of a block or cube
TARGET_SIZE, TARGET_HEIGHT = 0.1, 0.003  # m: a flat target square on the table


def _target_link(rgba) -> Link:
    return _box_link((TARGET_SIZE, TARGET_SIZE, TARGET_HEIGHT), rgba, 0.0, "target")


def _grasp(env, body: int, grasp_pose):
    """Key poses that grasp `body`: open PREGRASP_RISE above the grasp, then close at it; none when
    the hand already holds it. Returns the hand's yaw (`yaw = yield from _grasp(...)`).

    grasp_pose() -> ((x, y, z), yaw), read from the live state before each key pose (a nudge after
    the pre-grasp moves the grasp with it). Rolling back a grasp (Algorithm 1 line 16) returns the
    hand to the pre-grasp with its gripper open: the object is put down where it lay instead of
    dropped from wherever the hand came from; and a hand that arrives closed (after a rollback to
    a closed key pose) opens above the object, not on it."""
    if env.held() == body:
        return _ee_yaw(env)
    (x, y, z), yaw = grasp_pose()
    if not _hand_at(env, (x, y, z + PREGRASP_RISE), yaw, True):  # a rolled-back grasp leaves it there
        yield Action((x, y, z + PREGRASP_RISE), top_down(yaw), True, True)
    (x, y, z), yaw = grasp_pose()
    yield Action((x, y, z), top_down(yaw), False, True)
    return yaw


class StackBlocks(Task):
    """Stack n blocks of the named colour on the target square (RLBench stack_blocks)."""
    name, n_variations, max_steps = "stack_blocks", 2 * len(COLOR_NAMES), 27
    N_DISTRACTORS = 2
    PLACE_CLEARANCE = 0.008  # m: a block is released this far above its resting height

    def _spec(self, variation):
        return COLOR_NAMES[variation % len(COLOR_NAMES)], 2 + variation // len(COLOR_NAMES)

    def templates(self, variation):
        color, n = self._spec(variation)
        w = NUMBER_WORDS[n]
        return [f"stack {w} {color} blocks", f"place {w} of the {color} cubes on top of each other",
                f"build a tall tower out of {w} {color} cubes",
                f"arrange {w} {color} blocks in a vertical stack on the table top"]

    def build(self, env, rng, variation):
        color, n = self._spec(variation)
        others = [c for c in COLOR_NAMES if c != color]
        spots = _sample_positions(rng, n + self.N_DISTRACTORS + 1, (0.33, -0.22), (0.62, 0.22), 0.12)
        self.state["target"] = env.add("target", [_target_link(GREY)], (*spots[0], TARGET_HEIGHT / 2), fixed=True)
        colors = [color] * n + [others[int(i)] for i in rng.choice(len(others), self.N_DISTRACTORS, replace=False)]
        blocks = []
        for i, (c, xy) in enumerate(zip(colors, spots[1:])):
            blocks.append(env.add(f"block{i}", [_box_link((BLOCK,) * 3, _rgba(c), 0.1, "block")],
                                  (*xy, BLOCK / 2), rng.uniform(-math.pi, math.pi), graspable=True,
                                  recolorable=False))
        self.state["blocks"], self.state["n"] = blocks[:n], n
        return self.instruction(rng, variation)

    def _rests_on(self, env, block: int, below: int | None) -> bool:
        """`block` stands on `below` (None: on the target), as success() requires."""
        p = env.position(block)
        if below is None:
            return bool(np.linalg.norm(p[:2] - env.position(self.state["target"])[:2]) <= TARGET_SIZE / 2
                        and p[2] < BLOCK)
        q = env.position(below)
        return bool(np.linalg.norm(p[:2] - q[:2]) <= 0.03 and 0.04 < p[2] - q[2] < 0.06)

    def _tower(self, env) -> list:
        """The named blocks already stacked on the target, bottom up (a held one is not)."""
        tower = []
        while True:
            below = tower[-1] if tower else None
            on = [b for b in self.state["blocks"]
                  if b not in tower and b != env.held() and self._rests_on(env, b, below)]
            if not on:
                return tower
            tower.append(on[0])

    def expert(self, env):
        tower = self._tower(env)  # a plan made after a rollback goes on from the live tower
        for block in [b for b in self.state["blocks"] if b not in tower]:
            yaw = yield from _grasp(env, block, lambda: (tuple(env.position(block)), _quarter_turn(env.yaw(block))))
            base = env.position(tower[-1] if tower else self.state["target"])
            z = TARGET_HEIGHT + BLOCK / 2 + len(tower) * BLOCK + self.PLACE_CLEARANCE
            yield Action((base[0], base[1], z), top_down(yaw), True, True)
            tower.append(block)

    def success(self, env):
        if env.held() is not None:
            return False
        blocks = sorted((env.position(b) for b in self.state["blocks"]), key=lambda p: p[2])
        if np.linalg.norm(blocks[0][:2] - env.position(self.state["target"])[:2]) > TARGET_SIZE / 2:
            return False
        for lower, upper in zip(blocks, blocks[1:]):
            if np.linalg.norm(upper[:2] - lower[:2]) > 0.03 or not 0.04 < upper[2] - lower[2] < 0.06:
                return False
        return blocks[0][2] < BLOCK


class CloseJar(Task):
    """Put the lid on the jar of the named colour (RLBench close_jar; placing stands in for screwing)."""
    name, n_variations, max_steps = "close_jar", len(COLOR_NAMES), 12
    JAR_RADIUS, JAR_HEIGHT = 0.035, 0.08
    LID_RADIUS, LID_THICKNESS, KNOB = 0.042, 0.016, (0.025, 0.025, 0.04)
    LID_BOTTOM = -0.02  # m: the lid's frame sits 2 cm above its bottom face
    PLACE_CLEARANCE = 0.006

    def templates(self, variation):
        c = COLOR_NAMES[variation]
        return [f"close the {c} jar", f"screw on the {c} jar lid",
                f"grasping the lid, lift it from the table and use it to seal the {c} jar",
                f"pick up the lid from the table and put it on the {c} jar"]

    def build(self, env, rng, variation):
        color = COLOR_NAMES[variation]
        others = [c for c in COLOR_NAMES if c != color]
        distractor = others[int(rng.integers(len(others)))]
        spots = _sample_positions(rng, 3, (0.34, -0.2), (0.6, 0.2), 0.14)
        jars = []
        for i, (c, xy) in enumerate(zip((color, distractor), spots)):
            jar = Link("base", [Shape("cylinder", (self.JAR_RADIUS, self.JAR_HEIGHT), (0, 0, self.JAR_HEIGHT / 2), _rgba(c))],
                       0.0, "jar")
            jars.append(env.add(f"jar{i}", [jar], (*xy, 0.0), fixed=True, recolorable=False))
        lid = Link("base", [Shape("cylinder", (self.LID_RADIUS, self.LID_THICKNESS), (0, 0, self.LID_BOTTOM + self.LID_THICKNESS / 2), GREY),
                            Shape("box", self.KNOB, (0, 0, self.LID_BOTTOM + self.LID_THICKNESS + self.KNOB[2] / 2), DARK)],
                   0.05, "lid")
        self.state["lid"] = env.add("lid", [lid], (*spots[2], -self.LID_BOTTOM), rng.uniform(-math.pi, math.pi),
                                    graspable=True)
        self.state["jar"] = jars[0]
        return self.instruction(rng, variation)

    def _knob_centre(self):
        return self.LID_BOTTOM + self.LID_THICKNESS + self.KNOB[2] / 2

    def expert(self, env):
        lid = self.state["lid"]

        def grasp_pose():
            p = env.position(lid)
            return (p[0], p[1], p[2] + self._knob_centre()), _quarter_turn(env.yaw(lid))
        yaw = yield from _grasp(env, lid, grasp_pose)
        grip = env.ee_position()[2] - env.position(lid)[2]  # end effector above the lid frame
        jar = env.position(self.state["jar"])
        z = self.JAR_HEIGHT - self.LID_BOTTOM + grip + self.PLACE_CLEARANCE
        yield Action((jar[0], jar[1], z), top_down(yaw), True, True)
        yield Action((jar[0], jar[1], z + 0.1), top_down(yaw), True, False)

    def success(self, env):
        lid, jar = env.position(self.state["lid"]), env.position(self.state["jar"])
        seated = abs(lid[2] + self.LID_BOTTOM - self.JAR_HEIGHT) < 0.01
        return (env.held() is None and np.linalg.norm(lid[:2] - jar[:2]) < 0.02 and seated
                and env.tilt(self.state["lid"]) < 0.2)


class OpenDrawer(Task):
    """Open the named drawer of a three-drawer cabinet facing the front camera (RLBench open_drawer).

    Left and right are the robot's (+y is left). The gripper hooks its closed fingers behind the
    handle bar and pulls."""
    name, n_variations, max_steps = "open_drawer", 3, 9
    DRAWERS = ("left", "middle", "right")
    PITCH = 0.185  # m between drawer centres (y)
    CAB_DEPTH, CAB_HEIGHT = 0.2, 0.105
    DRAWER = (0.19, 0.17, 0.07)  # m: depth (x), width (y), height (z) of a drawer
    DRAWER_Z = 0.05  # m: height of a drawer's centre
    TRAVEL = 0.17  # m: the drawer joint's upper limit
    HANDLE_REACH = 0.08  # m from the drawer face to the bar's inner edge
    HOOK_GAP = 0.045  # m: the fingers go down this far in front of the face
    PULL = 0.15  # m
    OPEN = 0.1  # m of travel that counts as open
    CABINET_COLOR, DRAWER_COLOR = (0.55, 0.6, 0.7, 1.0), (0.85, 0.83, 0.75, 1.0)

    def templates(self, variation):
        d = self.DRAWERS[variation]
        return [f"open the {d} drawer", f"grip the {d} handle and pull the {d} drawer open",
                f"slide the {d} drawer open"]

    def _cabinet(self) -> list:
        D, H, P = self.CAB_DEPTH, self.CAB_HEIGHT, self.PITCH
        width = 3 * P + 0.01
        shell = [Shape("box", (D, width, 0.01), (0, 0, 0.005), self.CABINET_COLOR),
                 Shape("box", (D, width, 0.01), (0, 0, H - 0.005), self.CABINET_COLOR),
                 Shape("box", (0.01, width, H), (-D / 2 + 0.005, 0, H / 2), self.CABINET_COLOR)]
        shell += [Shape("box", (D, 0.01, H), (0, y * P, H / 2), self.CABINET_COLOR) for y in (-1.5, -0.5, 0.5, 1.5)]
        links = [Link("base", shell, 0.0, "cabinet")]
        d, w, h = self.DRAWER
        for k in range(3):
            drawer = [Shape("box", (d, w, 0.01), (0, 0, -h / 2 + 0.005), self.DRAWER_COLOR),
                      Shape("box", (d, 0.01, h - 0.015), (0, w / 2 - 0.005, 0.0075 - 0.0), self.DRAWER_COLOR),
                      Shape("box", (d, 0.01, h - 0.015), (0, -w / 2 + 0.005, 0.0075 - 0.0), self.DRAWER_COLOR),
                      Shape("box", (0.01, w, h - 0.015), (-d / 2 + 0.005, 0, 0.0075), self.DRAWER_COLOR),
                      Shape("box", (0.01, w + 0.01, h), (D / 2 - 0.005, 0, 0), self.DRAWER_COLOR)]
            links.append(Link(f"drawer{k}", drawer, 0.3, "drawer", "prismatic", "base",
                              (0.0, (1 - k) * P, self.DRAWER_Z), (1, 0, 0), (0.0, self.TRAVEL)))
            r = self.HANDLE_REACH
            handle = [Shape("box", (0.02, 0.12, 0.02), (r + 0.01, 0, 0), DARK),
                      Shape("box", (r, 0.015, 0.02), (r / 2, 0.05, 0), DARK),
                      Shape("box", (r, 0.015, 0.02), (r / 2, -0.05, 0), DARK)]
            links.append(Link(f"handle{k}", handle, 0.05, "handle", "fixed", f"drawer{k}", (D / 2, 0, 0)))
        return links

    def _build_cabinet(self, env, rng):
        face_x = rng.uniform(0.40, 0.44)
        body = env.add("cabinet", self._cabinet(), (face_x - self.CAB_DEPTH / 2, rng.uniform(-0.02, 0.02), 0.0),
                       fixed=True, disturbable=self.name == "open_drawer")
        for k in range(3):
            env.joint_friction(body, env.link(body, f"drawer{k}"), 3.0)
        self.state["cabinet"] = body
        return body

    def build(self, env, rng, variation):
        self._build_cabinet(env, rng)
        return self.instruction(rng, variation)

    def _hooked(self, env, face) -> bool:
        """The closed fingers are behind the handle bar: between the bar and the drawer's face,
        between the handle's side arms (at +-5 cm), at the bar's height (2 cm)."""
        e = env.ee_position() - face
        return (not env.robot.gripper_open and 0.0 < e[0] < self.HANDLE_REACH and abs(e[1]) < 0.04
                and abs(e[2]) < 0.02)

    def _open_expert(self, env, k: int):
        """Hook the closed fingers behind drawer k's handle and pull, from the live state: nothing
        if the drawer is open, only the pull if the fingers are hooked already (a rollback of the
        pull pushes the drawer shut and leaves them there)."""
        opened = self._opened(env, k)
        if opened > self.OPEN:
            return
        body = self.state["cabinet"]
        face = env.position(body, env.link(body, f"handle{k}"))  # the handle frame sits on the face
        x, y = face[0] + self.HOOK_GAP, face[1]
        if not self._hooked(env, face):
            if not _hand_at(env, (x, y, SAFE_Z), 0.0, False):
                yield Action((x, y, SAFE_Z), top_down(0.0), False, True)  # close the fingers up high
            yield Action((x, y, self.DRAWER_Z), top_down(0.0), False, False)
        closed_x = face[0] - opened  # drawers slide along world x; the pull ends alike from one left ajar
        yield Action((closed_x + self.HOOK_GAP + self.PULL, y, self.DRAWER_Z), top_down(0.0), False, False)

    def expert(self, env):
        yield from self._open_expert(env, env.variation)

    def _opened(self, env, k: int) -> float:
        body = self.state["cabinet"]
        return env.joint_position(body, env.link(body, f"drawer{k}"))

    def success(self, env):
        return self._opened(env, env.variation) > self.OPEN


class PutItemInDrawer(OpenDrawer):
    """Open the named drawer, then put the item from the cabinet's top into it (RLBench
    put_item_in_drawer)."""
    name, n_variations, max_steps = "put_item_in_drawer", 3, 21
    ITEM = 0.04  # m cube
    BEHIND_FRONT = 0.04  # m: the item goes this far behind the drawer's front, in the pulled-out part

    def templates(self, variation):
        d = self.DRAWERS[variation]
        return [f"put the item in the {d} drawer", f"put the block away in the {d} drawer",
                f"open the {d} drawer and place the block inside of it", f"leave the block in the {d} drawer"]

    def build(self, env, rng, variation):
        cabinet = self._build_cabinet(env, rng)
        top = env.position(cabinet)
        xy = (top[0] + rng.uniform(-0.03, 0.03), rng.uniform(-0.2, 0.2))
        color = COLORS[COLOR_NAMES[int(rng.integers(len(COLOR_NAMES)))]]
        self.state["item"] = env.add("item", [_box_link((self.ITEM,) * 3, (*color, 1.0), 0.05, "item")],
                                     (*xy, self.CAB_HEIGHT + self.ITEM / 2), rng.uniform(-math.pi / 4, math.pi / 4),
                                     graspable=True)
        return self.instruction(rng, variation)

    def expert(self, env):
        k = env.variation
        body = self.state["cabinet"]
        face = env.position(body, env.link(body, f"handle{k}"))
        pulling = self._opened(env, k) <= self.OPEN or self._hooked(env, face)
        yield from self._open_expert(env, k)
        if pulling:
            # straight up out of the handle, so that a rollback of the next move comes back up
            # here instead of along a straight line into the handle
            e = env.ee_position()
            yield Action((e[0], e[1], SAFE_Z), top_down(0.0), False, False)
        item = self.state["item"]
        yield from _grasp(env, item, lambda: (tuple(env.position(item)), _quarter_turn(env.yaw(item))))
        drawer = env.position(body, env.link(body, f"drawer{k}"))  # where the drawer is now
        bottom = drawer[2] - self.DRAWER[2] / 2 + 0.01
        grip = env.ee_position()[2] - env.position(item)[2]
        x = drawer[0] + self.DRAWER[0] / 2 - self.BEHIND_FRONT
        yield Action((x, drawer[1], bottom + self.ITEM / 2 + grip + 0.008), top_down(0.0), True, True)

    def success(self, env):
        body, k = self.state["cabinet"], env.variation
        local = env.to_local(body, env.position(self.state["item"]), env.link(body, f"drawer{k}"))
        d, w, h = self.DRAWER
        return env.held() is None and abs(local[0]) < d / 2 and abs(local[1]) < w / 2 and abs(local[2]) < h / 2


class TurnTap(Task):
    """Turn the named tap a quarter turn by pushing its lever round (RLBench turn_tap)."""
    name, n_variations, max_steps = "turn_tap", 2, 15
    SIDES = ("left", "right")  # the robot's left is +y
    STEM_HEIGHT, LEVER_LENGTH = 0.12, 0.11
    LEVER_Z = 0.135  # m: height of the lever's axis and centre line
    PUSH_RADIUS = 0.08  # m from the axis where the fingers push
    START_BEHIND = 0.5  # rad: the fingers start this far behind the lever (clear of it)
    PUSH_PAST = 0.15  # rad past a quarter turn: the lever lags the fingers by ~0.4 rad
    N_CHORDS = 3  # keyframes along the arc
    TURNED = math.radians(60.0)
    TAP_COLOR = (0.7, 0.72, 0.75, 1.0)

    def templates(self, variation):
        s = self.SIDES[variation]
        return [f"turn {s} tap", f"rotate the {s} tap", f"grasp the {s} tap and turn it"]

    def build(self, env, rng, variation):
        taps = []
        x = rng.uniform(0.44, 0.52)
        for i, side in enumerate((1, -1)):
            stem = Link("base", [Shape("cylinder", (0.025, self.STEM_HEIGHT), (0, 0, self.STEM_HEIGHT / 2), self.TAP_COLOR),
                                 Shape("box", (0.08, 0.08, 0.01), (0, 0, 0.005), self.TAP_COLOR)], 0.0, "tap")
            lever = Link("lever", [Shape("cylinder", (0.018, 0.02), (0, 0, 0), self.TAP_COLOR),
                                   Shape("box", (self.LEVER_LENGTH, 0.02, 0.02), (self.LEVER_LENGTH / 2, 0, 0), DARK)],
                         0.1, "handle", "revolute", "base", (0, 0, self.LEVER_Z), (0, 0, 1), (0.0, math.pi / 2))
            body = env.add(f"tap{i}", [stem, lever], (x + rng.uniform(-0.02, 0.02), side * rng.uniform(0.12, 0.14), 0.0),
                           rng.uniform(-0.3, 0.3), fixed=True, disturbable=True)
            env.joint_friction(body, 0, 0.5)
            taps.append(body)
        self.state["tap"] = taps[variation]
        return self.instruction(rng, variation)

    def _lever_angle(self, env) -> float:
        tap = self.state["tap"]
        return env.yaw(tap) + env.joint_position(tap, 0)

    def expert(self, env):
        tap = self.state["tap"]
        start = self._lever_angle(env) - self.START_BEHIND
        end = env.yaw(tap) + math.pi / 2 + self.PUSH_PAST
        yaw = _half_turn(start)
        for k in range(self.N_CHORDS + 1):
            a = start + (end - start) * k / self.N_CHORDS
            c = env.position(tap)  # live: a nudged tap moves the arc with it
            pos = (c[0] + self.PUSH_RADIUS * math.cos(a), c[1] + self.PUSH_RADIUS * math.sin(a), self.LEVER_Z)
            yield Action(pos, top_down(yaw), False, k == 0)
        yield Action((pos[0], pos[1], self.LEVER_Z + 0.1), top_down(yaw), False, False)

    def success(self, env):
        return env.joint_position(self.state["tap"], 0) > self.TURNED


class PushButtons(Task):
    """Push the named buttons in order (RLBench push_buttons): 1-3 presses, 20 first colours."""
    name, n_variations, max_steps = "push_buttons", 3 * len(COLOR_NAMES), 15
    N_BUTTONS = 3
    HOUSING = (0.07, 0.07, 0.02)
    CAP = (0.05, 0.05, 0.02)
    TRAVEL = 0.015  # m: the cap's joint limit
    PRESSED, RELEASED = -0.008, -0.004  # m: joint positions that latch and unlatch a press
    PRESS_DEPTH = 0.016  # m: fingertips commanded this far below the cap top (DESIGN.md: below it)
    SPRING_FORCE = 4.0  # N pushing the cap back up
    COLOR_STEPS = (0, 7, 13)  # the 2nd and 3rd colours are this far along COLOR_NAMES (distinct)

    def _sequence(self, variation):
        n, first = variation // len(COLOR_NAMES) + 1, variation % len(COLOR_NAMES)
        return [COLOR_NAMES[(first + s) % len(COLOR_NAMES)] for s in self.COLOR_STEPS[:n]]

    def templates(self, variation):
        seq = self._sequence(variation)
        return [", then ".join(f"{verb} the {c} button" for c in seq) for verb in ("push", "press")]

    def build(self, env, rng, variation):
        seq = self._sequence(variation)
        others = [c for c in COLOR_NAMES if c not in seq]
        colors = seq + [others[int(i)] for i in rng.choice(len(others), self.N_BUTTONS - len(seq), replace=False)]
        order = rng.permutation(self.N_BUTTONS)
        spots = _sample_positions(rng, self.N_BUTTONS, (0.36, -0.2), (0.6, 0.2), 0.13)
        buttons = {}
        for i in order:
            c = colors[i]
            housing = Link("base", [Shape("box", self.HOUSING, (0, 0, self.HOUSING[2] / 2), DARK)], 0.0, "button")
            cap = Link("cap", [Shape("box", self.CAP, (0, 0, self.CAP[2] / 2), _rgba(c))], 0.02, "button",
                       "prismatic", "base", (0, 0, self.HOUSING[2]), (0, 0, 1), (-self.TRAVEL, 0.0))
            body = env.add(f"button_{c}", [housing, cap], (*spots[i], 0.0), rng.uniform(-0.5, 0.5), fixed=True,
                           disturbable=True, recolorable=False)
            env.p.setJointMotorControl2(body, 0, env.p.POSITION_CONTROL, targetPosition=0.0, force=self.SPRING_FORCE)
            buttons[c] = body
        self.state.update(buttons=buttons, sequence=seq, presses=[], down=set())
        return self.instruction(rng, variation)

    def on_substep(self, env):
        for color, body in self.state["buttons"].items():
            q = env.joint_position(body, 0)
            if q < self.PRESSED and color not in self.state["down"]:
                self.state["down"].add(color)
                self.state["presses"].append(color)
            elif q > self.RELEASED:
                self.state["down"].discard(color)

    def _pressed_in_order(self) -> int:
        """How many buttons of the sequence have been pressed in order, as RLBench's
        ConditionSet(order_matters=True) counts: a press of the next one advances, any other press
        neither advances nor undoes (a rollback to a press pose presses that button again)."""
        n, sequence = 0, self.state["sequence"]
        for color in self.state["presses"]:
            if n < len(sequence) and color == sequence[n]:
                n += 1
        return n

    def expert(self, env):
        top = self.HOUSING[2] + self.CAP[2]
        todo = self.state["sequence"][self._pressed_in_order():]  # after a rollback: the rest
        if todo and env.robot.gripper_open:
            first = env.position(self.state["buttons"][todo[0]])
            yield Action((first[0], first[1], SAFE_Z), top_down(0.0), False, True)  # close the fingers
        for color in todo:
            b = env.position(self.state["buttons"][color])
            yield Action((b[0], b[1], top - self.PRESS_DEPTH + FINGERTIP_BELOW_EE), top_down(0.0), False, True)
        x, y = (b[0], b[1]) if todo else env.ee_position()[:2]  # let go of a button still held down
        yield Action((x, y, top + 0.1), top_down(0.0), False, False)

    def success(self, env):
        return self._pressed_in_order() == len(self.state["sequence"]) and not self.state["down"]


class SlideBlockToTarget(Task):
    """Push the block onto the target of the named colour with the closed gripper (RLBench
    slide_block_to_color_target)."""
    name, n_variations, max_steps = "slide_block_to_target", 4, 12
    TARGET_COLORS = ("green", "blue", "yellow", "magenta")
    RADIUS = 0.16  # m from the block to each target
    PUSHER = 0.02  # m: half the closed fingers' width along the push
    GAP = 0.015  # m between the fingers and the block before the push
    SHORT = 0.04  # m: the first push stops this short; the second one re-aims at the target
    BLOCK_COLOR = (0.9, 0.25, 0.2, 1.0)

    def templates(self, variation):
        c = self.TARGET_COLORS[variation]
        return [f"slide the block to {c} target", f"push the block until it is sitting on top of the {c} target",
                f"slide the block onto the {c} square"]

    def build(self, env, rng, variation):
        block_xy = np.array([rng.uniform(0.44, 0.5), rng.uniform(-0.05, 0.05)])
        base = rng.uniform(0, 2 * math.pi)
        colors = rng.permutation(len(self.TARGET_COLORS))
        targets = {}
        for k, ci in enumerate(colors):
            a = base + k * math.pi / 2 + rng.uniform(-0.2, 0.2)
            xy = block_xy + self.RADIUS * np.array([math.cos(a), math.sin(a)])
            targets[int(ci)] = env.add(f"target{k}", [_target_link(_rgba(self.TARGET_COLORS[ci]))],
                                       (*xy, TARGET_HEIGHT / 2), fixed=True, recolorable=False)
        self.state["target"] = targets[variation]
        self.state["block"] = env.add("block", [_box_link((BLOCK,) * 3, self.BLOCK_COLOR, 0.1, "block")],
                                      (*block_xy, BLOCK / 2), rng.uniform(-0.3, 0.3))
        return self.instruction(rng, variation)

    def _push_line(self, env):
        block, target = env.position(self.state["block"])[:2], env.position(self.state["target"])[:2]
        d = (target - block) / max(np.linalg.norm(target - block), 1e-6)
        return block, target, d

    def expert(self, env):
        contact = BLOCK / 2 + self.PUSHER
        z = BLOCK / 2
        for stop_short in (self.SHORT, 0.0):  # a long push, then a short one re-aimed from behind
            block, target, d = self._push_line(env)
            if np.linalg.norm(target - block) <= 2 * stop_short:
                continue  # the long push would not move it (a rollback moved the hand back, not the block)
            yaw = _closing_yaw((-d[1], d[0]))  # the closing axis across the push: the wider face leads
            start = block - d * (contact + self.GAP)
            yield Action((*start, z), top_down(yaw), False, True)
            end = target - d * (contact + stop_short)
            yield Action((*end, z), top_down(yaw), False, False)

    def success(self, env):
        block, target = env.position(self.state["block"]), env.position(self.state["target"])
        return np.linalg.norm(block[:2] - target[:2]) < 0.04 and block[2] < BLOCK


def _tool_key_pose(env, tool: int, tool_yaw: float, point_local, point_world, tool_z: float):
    """End-effector (position, yaw) that puts the held tool's local point `point_local` (xy) at
    `point_world` (xy) with the tool turned to `tool_yaw` and its frame at height `tool_z`."""
    grip = env.to_local(tool, env.ee_position())  # where the hand holds the tool, in its frame
    ee_yaw = _ee_yaw(env)
    turn = math.atan2(math.sin(tool_yaw - env.yaw(tool)), math.cos(tool_yaw - env.yaw(tool)))
    c, s = math.cos(tool_yaw), math.sin(tool_yaw)
    rot = np.array([[c, -s], [s, c]])
    origin = np.asarray(point_world) - rot @ np.asarray(point_local)
    xy = origin + rot @ grip[:2]
    return (xy[0], xy[1], tool_z + grip[2]), ee_yaw + turn


class ReachAndDrag(Task):
    """Grasp the stick and drag the cube onto the target of the named colour (RLBench
    reach_and_drag). The stick is held across the drag direction, like a rake."""
    name, n_variations, max_steps = "reach_and_drag", len(COLOR_NAMES), 12
    STICK = (0.02, 0.3, 0.025)  # m: lying along its local y
    GRIP_Z = 0.02  # m: end-effector height that grips the stick lying on the table
    DRAG_Z = 0.025  # m: lifts the held stick 5 mm off the table
    GAP = 0.02  # m between the stick and the cube before the drag
    GRIP_ALONG = 0.1  # m from the stick's centre to where it is held
    CONTACT_ALONG = 0.03  # m past the centre, on the other side, where it drags the cube
    N_TARGETS = 3
    STICK_COLOR, CUBE_COLOR = (0.55, 0.35, 0.2, 1.0), (0.2, 0.4, 0.9, 1.0)

    def templates(self, variation):
        c = COLOR_NAMES[variation]
        return [f"use the stick to drag the cube onto the {c} target",
                f"pick up the stick and use it to push or pull the cube onto the {c} target",
                f"drag the block towards the {c} square on the table top"]

    def build(self, env, rng, variation):
        color = COLOR_NAMES[variation]
        others = [c for c in COLOR_NAMES if c != color]
        colors = [color] + [others[int(i)] for i in rng.choice(len(others), self.N_TARGETS - 1, replace=False)]
        slots = rng.permutation(self.N_TARGETS)
        targets = []
        for k, c in enumerate(colors):
            xy = (rng.uniform(0.46, 0.48), (slots[k] - 1) * 0.17 + rng.uniform(-0.01, 0.01))
            targets.append(env.add(f"target{k}", [_target_link(_rgba(c))], (*xy, TARGET_HEIGHT / 2), fixed=True,
                                   recolorable=False))
        self.state["target"] = targets[0]
        self.state["stick"] = env.add("stick", [_box_link(self.STICK, self.STICK_COLOR, 0.1, "stick")],
                                      (rng.uniform(0.36, 0.39), rng.uniform(-0.05, 0.05), self.STICK[2] / 2),
                                      rng.uniform(-0.15, 0.15), graspable=True)
        self.state["cube"] = env.add("cube", [_box_link((BLOCK,) * 3, self.CUBE_COLOR, 0.1, "block")],
                                     (rng.uniform(0.61, 0.64), rng.uniform(-0.12, 0.12), BLOCK / 2),
                                     rng.uniform(-0.3, 0.3))
        return self.instruction(rng, variation)

    def _drag_line(self, env):
        cube, target = env.position(self.state["cube"])[:2], env.position(self.state["target"])[:2]
        return cube, target, (target - cube) / max(np.linalg.norm(target - cube), 1e-6)

    def _drag_plan(self, env, grip_yaw: float, stick_yaw: float):
        """The stick's yaw during the drag (across d, turned so the gripper's yaw stays within
        [-pi/2, pi/2): the wrist has a dead zone beyond) and which end to hold (the one nearer the
        robot during the drag)."""
        cube, target, d = self._drag_line(env)
        across = math.atan2(d[1], d[0])
        tool_yaw = next(across + k * math.pi for k in range(-3, 4)
                        if -math.pi / 2 <= grip_yaw + across + k * math.pi - stick_yaw < math.pi / 2)
        along = np.array([-math.sin(tool_yaw), math.cos(tool_yaw)])  # the stick's length during the drag
        end = 1.0 if along[0] < 0 else -1.0
        return tool_yaw - stick_yaw, end

    def _grip(self, env) -> tuple:
        """The grasp ((x, y, z), yaw) on the stick as it lies, and its _drag_plan (turn, end)."""
        s, ys = env.position(self.state["stick"]), env.yaw(self.state["stick"])
        grip_yaw = _closing_yaw((math.cos(ys), math.sin(ys)))
        turn, end = self._drag_plan(env, grip_yaw, ys)
        grip = s[:2] + end * self.GRIP_ALONG * np.array([-math.sin(ys), math.cos(ys)])
        return ((*grip, self.GRIP_Z), grip_yaw), turn, end

    def expert(self, env):
        stick = self.state["stick"]
        ys = env.yaw(stick)
        if env.held() == stick:  # a rollback left it in the hand: drag with the end that is held
            turn, _ = self._drag_plan(env, _ee_yaw(env), ys)
            end = 1.0 if env.to_local(stick, env.ee_position())[1] > 0 else -1.0
        else:
            _, turn, end = self._grip(env)
            yield from _grasp(env, stick, lambda: self._grip(env)[0])
        contact = (0.0, -end * self.CONTACT_ALONG)  # the cube meets the stick here, far from the fingers
        reach = BLOCK / 2 + self.STICK[0] / 2
        z = self.DRAG_Z - (self.GRIP_Z - self.STICK[2] / 2)
        cube, target, d = self._drag_line(env)
        pos, yaw = _tool_key_pose(env, stick, ys + turn, contact, cube - d * (reach + self.GAP), z)
        yield Action(pos, top_down(yaw), False, True)
        cube, target, d = self._drag_line(env)
        pos, yaw = _tool_key_pose(env, stick, env.yaw(stick), contact, target - d * reach, z)
        yield Action(pos, top_down(yaw), False, False)

    def success(self, env):
        cube, target = env.position(self.state["cube"]), env.position(self.state["target"])
        return np.linalg.norm(cube[:2] - target[:2]) < 0.04 and cube[2] < BLOCK


class SweepToDustpan(Task):
    """Grasp the broom and sweep the dirt into the named dustpan (RLBench sweep_to_dustpan)."""
    name, n_variations, max_steps = "sweep_to_dustpan", 2, 12
    SIZES = ("small", "large")
    PAN_INNER = ((0.08, 0.15), (0.1, 0.2))  # m: depth (local x) and width (local y) inside the walls
    WALL = (0.01, 0.03)  # m: thickness, height
    PAN_X, PAN_Y = 0.62, 0.16  # m: where the dustpans stand (either side), open towards the dirt
    HANDLE = (0.14, 0.02, 0.02)  # m: along the broom's local x
    HEAD = (0.03, 0.12, 0.025)
    HEAD_X = 0.085  # m: the head's centre on the broom's local x
    GRIP_X = 0.0  # m: the gripper holds the handle here
    GRIP_Z = 0.018  # m: end-effector height that grips the handle lying on the table
    LIFT = 0.004  # m: the head sweeps this far above the table
    DIRT, N_DIRT = 0.025, 2
    GAP = 0.025  # m between the head and the dirt before the sweep
    BROOM_COLOR, DIRT_COLOR, PAN_COLOR = (0.85, 0.7, 0.3, 1.0), (0.35, 0.25, 0.15, 1.0), (0.3, 0.55, 0.35, 1.0)

    def templates(self, variation):
        s = self.SIZES[variation]
        return [f"sweep dirt to the {s} dustpan", f"sweep the dirt up into the {s} dustpan",
                f"use the broom to brush the dirt into the {s} dustpan"]

    def _dustpan(self, depth, width) -> list:
        t, h = self.WALL
        shapes = [Shape("box", (t, width + 2 * t, h), (depth / 2 + t / 2, 0, h / 2), self.PAN_COLOR),
                  Shape("box", (depth, t, h), (0, width / 2 + t / 2, h / 2), self.PAN_COLOR),
                  Shape("box", (depth, t, h), (0, -width / 2 - t / 2, h / 2), self.PAN_COLOR),
                  Shape("box", (depth, width, 0.002), (0, 0, 0.001), self.PAN_COLOR, collide=False)]
        return [Link("base", shapes, 0.0, "dustpan")]

    def build(self, env, rng, variation):
        sides = (1, -1) if rng.random() < 0.5 else (-1, 1)
        centre = np.array([rng.uniform(0.42, 0.45), rng.uniform(-0.02, 0.02)])
        pans = []
        for i, ((depth, width), side) in enumerate(zip(self.PAN_INNER, sides)):
            xy = np.array([self.PAN_X + rng.uniform(-0.01, 0.01), side * self.PAN_Y + rng.uniform(-0.01, 0.01)])
            facing = math.atan2(*(xy - centre)[::-1])  # the open side faces the dirt
            pans.append(env.add(f"dustpan_{self.SIZES[i]}", self._dustpan(depth, width), (*xy, 0.0), facing, fixed=True))
        self.state["pan"], self.state["pan_inner"] = pans[variation], self.PAN_INNER[variation]
        dirt = []
        for k, dy in enumerate(np.linspace(-0.015, 0.015, self.N_DIRT)):
            xy = centre + (rng.uniform(-0.005, 0.005), dy + rng.uniform(-0.005, 0.005))
            dirt.append(env.add(f"dirt{k}", [_box_link((self.DIRT,) * 3, self.DIRT_COLOR, 0.02, "dirt")],
                                (*xy, self.DIRT / 2), rng.uniform(-0.5, 0.5)))
        self.state["dirt"] = dirt
        broom = [Link("base", [Shape("box", self.HANDLE, (0, 0, 0), self.BROOM_COLOR),
                               Shape("box", self.HEAD, (self.HEAD_X, 0, (self.HEAD[2] - self.HANDLE[2]) / 2), DARK)],
                      0.1, "broom")]
        self.state["broom"] = env.add("broom", broom, (rng.uniform(0.32, 0.34), -sides[variation] * 0.21,
                                                       self.HANDLE[2] / 2), rng.uniform(-0.1, 0.1), graspable=True)
        return self.instruction(rng, variation)

    def expert(self, env):
        broom = self.state["broom"]

        def grasp_pose():
            b, yb = env.position(broom), env.yaw(broom)
            grip = b[:2] + self.GRIP_X * np.array([math.cos(yb), math.sin(yb)])
            return (*grip, self.GRIP_Z), _closing_yaw((-math.sin(yb), math.cos(yb)))
        yield from _grasp(env, broom, grasp_pose)  # none if the broom is held already
        dirt = np.mean([env.position(d)[:2] for d in self.state["dirt"]], 0)
        pan = env.position(self.state["pan"])[:2]
        d = (pan - dirt) / np.linalg.norm(pan - dirt)
        sweep_yaw = math.atan2(d[1], d[0])  # the handle points along the sweep, head first
        head = dirt - d * (self.DIRT / 2 + self.HEAD[0] / 2 + self.GAP)
        z = self.HANDLE[2] / 2 + self.LIFT
        pos, yaw = _tool_key_pose(env, broom, sweep_yaw, (self.HEAD_X, 0.0), head, z)
        yield Action(pos, top_down(yaw), False, True)
        shift = pan - d * (self.DIRT / 2 + self.HEAD[0] / 2) - head
        yield Action((pos[0] + shift[0], pos[1] + shift[1], pos[2]), top_down(yaw), False, False)

    def success(self, env):
        depth, width = self.state["pan_inner"]
        for d in self.state["dirt"]:
            local = env.to_local(self.state["pan"], env.position(d))
            if abs(local[0]) > depth / 2 or abs(local[1]) > width / 2:
                return False
        return True


class MeatOffGrill(Task):
    """Take the named piece of meat off the grill and put it on the plate (RLBench meat_off_grill)."""
    name, n_variations, max_steps = "meat_off_grill", 2, 12
    MEATS = ("chicken", "steak")
    MEAT_SIZE = {"chicken": (0.045, 0.07, 0.035), "steak": (0.05, 0.085, 0.022)}  # narrow side along x
    MEAT_COLOR = {"chicken": (0.85, 0.65, 0.35, 1.0), "steak": (0.5, 0.12, 0.1, 1.0)}
    GRILL = (0.24, 0.22, 0.05)
    BAR_HEIGHT = 0.01
    PLATE = (0.12, 0.12, 0.005)
    PLATE_COLOR = (0.95, 0.95, 0.95, 1.0)

    def templates(self, variation):
        m = self.MEATS[variation]
        return [f"take the {m} off the grill", f"pick the {m} up from the grill and set it down on the plate",
                f"remove the {m} from the grill and put it on the plate"]

    def build(self, env, rng, variation):
        gx, gy, gz = self.GRILL
        top = gz + self.BAR_HEIGHT
        shapes = [Shape("box", self.GRILL, (0, 0, gz / 2), DARK)]
        shapes += [Shape("box", (gx, 0.012, self.BAR_HEIGHT), (0, y, gz + self.BAR_HEIGHT / 2), GREY)
                   for y in np.linspace(-0.08, 0.08, 5)]
        grill_xy = np.array([rng.uniform(0.48, 0.52), rng.uniform(-0.1, -0.06) * (1 if rng.random() < 0.5 else -1)])
        env.add("grill", [Link("base", shapes, 0.0, "grill")], (*grill_xy, 0.0), fixed=True)
        plate_xy = (rng.uniform(0.45, 0.52), -np.sign(grill_xy[1]) * rng.uniform(0.17, 0.2))
        self.state["plate"] = env.add("plate", [_box_link(self.PLATE, self.PLATE_COLOR, 0.0, "target")],
                                      (*plate_xy, self.PLATE[2] / 2), fixed=True)
        meats = {}
        for m, dy in zip(self.MEATS, (0.05, -0.05) if rng.random() < 0.5 else (-0.05, 0.05)):
            size = self.MEAT_SIZE[m]
            xy = grill_xy + (rng.uniform(-0.03, 0.03), dy)
            meats[m] = env.add(m, [_box_link(size, self.MEAT_COLOR[m], 0.05, "meat")], (*xy, top + size[2] / 2),
                               rng.uniform(-0.3, 0.3), graspable=True, recolorable=False)
        self.state["meat"], self.state["grill_top"] = meats[self.MEATS[variation]], top
        self.state["size"] = self.MEAT_SIZE[self.MEATS[variation]]
        return self.instruction(rng, variation)

    def expert(self, env):
        meat = self.state["meat"]

        def grasp_pose():
            p, ym = env.position(meat), env.yaw(meat)
            z = max(p[2], self.state["grill_top"] + FINGERTIP_BELOW_EE + 0.003)  # fingertips clear the bars
            return (p[0], p[1], z), _closing_yaw((math.cos(ym), math.sin(ym)))  # close across the narrow side
        yaw = yield from _grasp(env, meat, grasp_pose)
        grip = env.ee_position()[2] - env.position(meat)[2]
        plate = env.position(self.state["plate"])
        z = self.PLATE[2] + self.state["size"][2] / 2 + grip + 0.01
        yield Action((plate[0], plate[1], z), top_down(yaw), True, True)
        yield Action((plate[0], plate[1], z + 0.1), top_down(yaw), True, False)

    def success(self, env):
        meat, plate = env.position(self.state["meat"]), env.position(self.state["plate"])
        return (env.held() is None and np.linalg.norm(meat[:2] - plate[:2]) < self.PLATE[0] / 2
                and meat[2] < self.PLATE[2] + self.state["size"][2])


# ----------------------------------------------------------------------------------------------
# Table 2: HiveFormer's six tasks, built from the same parts
# ----------------------------------------------------------------------------------------------

def _wrap(angle: float) -> float:
    """An angle in radians wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _placing_yaw(env, body: int, goal_yaw: float) -> float:
    """The yaw to turn a held `body` (symmetric under a half turn) to, goal_yaw or goal_yaw + pi,
    whichever keeps the hand's yaw nearer zero (the wrist's range ends a little past +-pi/2)."""
    hand = _ee_yaw(env)
    return min((goal_yaw, goal_yaw + math.pi), key=lambda y: abs(hand + _wrap(y - env.yaw(body))))


class BasketballInHoop(Task):
    """Drop the ball of the named colour through the hoop (RLBench basketball_in_hoop).

    The hoop's net is closed at the bottom, so a ball that went through stays in it: the success
    check reads a state (the ball inside the net), not the moment it passed the rim."""
    name, n_variations, max_steps = "basketball_in_hoop", 4, 9
    BALL_COLORS = ("orange", "red", "blue", "green")
    BALL_RADIUS, BALL_MASS = 0.03, 0.05  # m, kg
    ROLLING_FRICTION = 0.002  # a ball rolling at 0.2 m/s stops within 3 cm (without: 26 cm and still rolling)
    RIM_HEIGHT = 0.16  # m: the rim's top; a carried ball crosses at SAFE_Z 7 cm above it
    RIM_DEPTH = 0.015  # m: the rim is the top of the net's walls, in its own colour
    NET_INNER, NET_DEPTH, WALL = 0.1, 0.07, 0.008  # m: the square net's inside, rim top to floor, wall
    POLE = (0.02, 0.02)  # m: the pole's cross-section, standing behind the net
    POLE_BEHIND = 0.1  # m from the net's centre to the pole, away from the robot
    DROP_CLEARANCE = 0.015  # m between the ball's bottom and the rim's top when it is let go
    HOOP_COLOR, RIM_COLOR, NET_COLOR = (0.3, 0.3, 0.35, 1.0), (0.9, 0.35, 0.1, 1.0), (0.92, 0.92, 0.92, 1.0)

    def templates(self, variation):
        c = self.BALL_COLORS[variation]
        return [f"put the {c} ball in the hoop", f"drop the {c} ball through the hoop",
                f"pick up the {c} basketball and drop it into the net",
                f"score a basket with the {c} ball"]

    def _hoop(self) -> list:
        h, d, w, n = self.RIM_HEIGHT, self.NET_DEPTH, self.WALL, self.NET_INNER
        floor = h - d  # the net's floor (top face)
        shapes = [Shape("box", (n + 2 * w, n + 2 * w, w), (0, 0, floor - w / 2), self.NET_COLOR)]
        for z0, z1, rgba in ((floor - w, h - self.RIM_DEPTH, self.NET_COLOR), (h - self.RIM_DEPTH, h, self.RIM_COLOR)):
            for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                size = (w, n + 2 * w, z1 - z0) if sx else (n, w, z1 - z0)
                shapes.append(Shape("box", size, (sx * (n + w) / 2, sy * (n + w) / 2, (z0 + z1) / 2), rgba))
        px, arm = self.POLE_BEHIND, self.POLE_BEHIND - n / 2 - w
        shapes += [Shape("box", (*self.POLE, h), (px, 0, h / 2), self.HOOP_COLOR),
                   Shape("box", (0.08, 0.08, 0.01), (px, 0, 0.005), self.HOOP_COLOR),
                   Shape("box", (arm, 0.02, 0.02), (px - arm / 2, 0, h - 0.01), self.HOOP_COLOR)]
        return [Link("base", shapes, 0.0, "hoop")]

    def build(self, env, rng, variation):
        color = self.BALL_COLORS[variation]
        others = [c for c in self.BALL_COLORS if c != color]
        side = 1 if rng.random() < 0.5 else -1
        xy = np.array([rng.uniform(0.52, 0.56), side * rng.uniform(0.06, 0.16)])
        facing = math.atan2(xy[1], xy[0]) + rng.uniform(-0.2, 0.2)  # the pole behind, away from the robot
        self.state["hoop"] = env.add("hoop", self._hoop(), (*xy, 0.0), facing, fixed=True)
        balls = []  # on the other side, where the hoop does not hide them from the front camera
        y = sorted((-side * 0.02, -side * 0.22))
        spots = _sample_positions(rng, 2, (0.3, y[0]), (0.44, y[1]), 0.1)
        for i, (c, spot) in enumerate(zip((color, others[int(rng.integers(len(others)))]), spots)):
            ball = Link("base", [Shape("sphere", (self.BALL_RADIUS,), rgba=_rgba(c))], self.BALL_MASS, "ball")
            body = env.add(f"ball{i}", [ball], (*spot, self.BALL_RADIUS), graspable=True, recolorable=False)
            env.p.changeDynamics(body, -1, rollingFriction=self.ROLLING_FRICTION,
                                 spinningFriction=self.ROLLING_FRICTION)
            balls.append(body)
        self.state["ball"] = balls[0]
        return self.instruction(rng, variation)

    def expert(self, env):
        ball = self.state["ball"]
        yaw = yield from _grasp(env, ball, lambda: (tuple(env.position(ball)), 0.0))  # a ball has no sides
        grip = env.ee_position() - env.position(ball)  # where the hand holds it: the ball goes over the net
        net = env.position(self.state["hoop"])
        z = self.RIM_HEIGHT + self.DROP_CLEARANCE + self.BALL_RADIUS + grip[2]
        yield Action((net[0] + grip[0], net[1] + grip[1], z), top_down(yaw), True, True)

    def success(self, env):
        local = env.to_local(self.state["hoop"], env.position(self.state["ball"]))
        return bool(env.held() is None and np.all(np.abs(local[:2]) < self.NET_INNER / 2)
                    and self.RIM_HEIGHT - self.NET_DEPTH < local[2] < self.RIM_HEIGHT)


class ChangeClock(Task):
    """Turn the clock's hand to the named hour (RLBench change_clock). The clock lies face up;
    its hand turns about a hinge at the centre and the closed fingers push it round, as turn_tap
    pushes its lever; the success check is the hand pointing at the hour (within half an hour)."""
    name, n_variations, max_steps = "change_clock", 4, 21
    HOURS = ("twelve", "three", "six", "nine")  # a quarter turn apart, clockwise from twelve
    DIAL_RADIUS, DIAL_HEIGHT = 0.09, 0.02  # m
    HAND = (0.075, 0.012, 0.012)  # m: length from the hinge, width, height
    HAND_LIFT = 0.018  # m: the hand's underside above the dial: the fingertips stay clear of the dial
    HUB_RADIUS = 0.012
    PUSH_RADIUS = 0.05  # m from the hinge where the fingers push
    PUSHER_HALF_WIDTH = 0.0145  # m: half the closed fingers' thickness across the closing axis (measured)
    START_BEHIND = 1.2  # rad: the fingers come down this far behind the hand, clear of it at any yaw
    MAX_CHORD = math.radians(50.0)  # keyframes along the arc at most this far apart
    START_OFFSET = (math.radians(60.0), math.radians(120.0))  # the hand starts this far from the hour
    TOLERANCE = math.radians(15.0)  # half an hour: the hand points at the named hour, not a neighbour
    FRICTION = 0.5  # N m at the hinge: the hand stays where the fingers leave it
    DIAL_COLOR, MARK_COLOR, TWELVE_COLOR = (0.95, 0.93, 0.85, 1.0), DARK, (0.85, 0.1, 0.1, 1.0)

    def templates(self, variation):
        h = self.HOURS[variation]
        return [f"change the clock to show {h} o'clock", f"set the clock to {h} o'clock",
                f"turn the hand of the clock to {h}", f"make the clock say {h} o'clock"]

    def _clock(self) -> list:
        r, hd = self.DIAL_RADIUS, self.DIAL_HEIGHT
        dial = [Shape("cylinder", (r, hd), (0, 0, hd / 2), self.DIAL_COLOR)]
        for k in range(4):  # drawn hour marks at 12, 3, 6 and 9 (twelve in red); nothing to catch a finger
            a = -k * math.pi / 2
            size = (0.014, 0.006, 0.001) if k % 2 == 0 else (0.006, 0.014, 0.001)
            dial.append(Shape("box", size, (0.8 * r * math.cos(a), 0.8 * r * math.sin(a), hd + 0.0005),
                              self.TWELVE_COLOR if k == 0 else self.MARK_COLOR, collide=False))
        length, _, height = self.HAND
        top = self.HAND_LIFT + height
        hand = [Shape("cylinder", (self.HUB_RADIUS, top), (0, 0, top / 2), DARK),
                Shape("box", self.HAND, (length / 2, 0, self.HAND_LIFT + height / 2), DARK)]
        return [Link("base", dial, 0.0, "clock"),
                Link("hand", hand, 0.05, "handle", "revolute", "base", (0, 0, hd), (0, 0, 1),
                     (-4 * math.pi, 4 * math.pi))]  # a clock's hand goes round and round

    def build(self, env, rng, variation):
        xy = (rng.uniform(0.44, 0.52), rng.uniform(-0.1, 0.1))
        body = env.add("clock", self._clock(), (*xy, 0.0), rng.uniform(-0.4, 0.4), fixed=True, disturbable=True)
        env.joint_friction(body, 0, self.FRICTION)
        side = 1 if rng.random() < 0.5 else -1
        env.p.resetJointState(body, 0, self._hour_angle(variation) + side * rng.uniform(*self.START_OFFSET))
        self.state["clock"] = body
        return self.instruction(rng, variation)

    def _hour_angle(self, variation: int) -> float:
        """The hinge angle at which the hand points at the named hour: twelve is the clock's +x,
        the hours run clockwise seen from above."""
        return -variation * math.pi / 2

    def _error(self, env) -> float:
        """How far the hand must still turn (radians, + counterclockwise) to point at the hour."""
        return _wrap(self._hour_angle(env.variation) - env.joint_position(self.state["clock"], 0))

    def expert(self, env):
        clock = self.state["clock"]
        error = self._error(env)  # from the live hand: after a rollback, the rest of the turn
        if abs(error) < self.TOLERANCE:
            return
        s = 1.0 if error > 0 else -1.0
        now = env.yaw(clock) + env.joint_position(clock, 0)  # the hand's direction in the world
        lead = (self.PUSHER_HALF_WIDTH + self.HAND[1] / 2) / self.PUSH_RADIUS  # rad: the hand leads the fingers
        start, end = now - s * self.START_BEHIND, now + error - s * lead
        n = max(1, math.ceil(abs(end - start) / self.MAX_CHORD))
        yaw = _half_turn(end + math.pi / 2)  # the closing axis along the hand at the end: the fingers' flat pushes it
        z = self.DIAL_HEIGHT + self.HAND_LIFT + self.HAND[2] / 2

        def on_arc(a):
            c = env.position(clock)  # live: a nudged clock moves the arc with it
            return (c[0] + self.PUSH_RADIUS * math.cos(a), c[1] + self.PUSH_RADIUS * math.sin(a))
        if env.robot.gripper_open:  # close the fingers up high: open, they would come down on the hand
            yield Action((*on_arc(start), SAFE_Z), top_down(yaw), False, True)
        for k in range(n + 1):
            a = start + (end - start) * k / n
            yield Action((*on_arc(a), z), top_down(yaw), False, k == 0)
        yield Action((*on_arc(end), z + 0.1), top_down(yaw), False, False)

    def success(self, env):
        return abs(self._error(env)) < self.TOLERANCE


class PhoneOnBase(Task):
    """Put the phone on the base of the named colour, lined up with it (RLBench phone_on_base)."""
    name, n_variations, max_steps = "phone_on_base", 4, 9
    BASE_COLORS = ("red", "blue", "green", "yellow")
    PHONE = (0.045, 0.09, 0.022)  # m: narrow side along its local x, lying flat
    BASE = (0.075, 0.125, 0.012)  # m: a pad a little larger than the phone
    PLACE_CLEARANCE = 0.002  # m: let go this far above the pad (from 6 mm it spun by up to 22 deg as the fingers opened)
    CENTRED, ALIGNED = 0.02, math.radians(30.0)  # m, rad: on the base, lined up with it (success; placed: < 14 deg)
    PHONE_COLOR = (0.12, 0.12, 0.14, 1.0)

    def templates(self, variation):
        c = self.BASE_COLORS[variation]
        return [f"put the phone on the {c} base", f"put the phone on the {c} stand",
                f"grasping the phone, put it on the {c} base", f"put the phone back on the {c} base"]

    def build(self, env, rng, variation):
        color = self.BASE_COLORS[variation]
        others = [c for c in self.BASE_COLORS if c != color]
        spots = _sample_positions(rng, 3, (0.36, -0.2), (0.58, 0.2), 0.16)
        bases = []
        for i, (c, xy) in enumerate(zip((color, others[int(rng.integers(len(others)))]), spots)):
            bases.append(env.add(f"base{i}", [_box_link(self.BASE, _rgba(c), 0.0, "target")], (*xy, self.BASE[2] / 2),
                                 rng.uniform(-0.5, 0.5), fixed=True, recolorable=False))
        self.state["base"] = bases[0]
        self.state["phone"] = env.add("phone", [_box_link(self.PHONE, self.PHONE_COLOR, 0.1, "phone")],
                                      (*spots[2], self.PHONE[2] / 2), rng.uniform(-math.pi, math.pi), graspable=True)
        return self.instruction(rng, variation)

    def expert(self, env):
        phone = self.state["phone"]

        def grasp_pose():
            p, yp = env.position(phone), env.yaw(phone)
            z = max(p[2], FINGERTIP_BELOW_EE + 0.003)  # the fingertips stay clear of the table
            return (p[0], p[1], z), _closing_yaw((math.cos(yp), math.sin(yp)))  # across the narrow side
        yield from _grasp(env, phone, grasp_pose)
        base = self.state["base"]
        z = self.BASE[2] + self.PHONE[2] / 2 + self.PLACE_CLEARANCE
        pos, yaw = _tool_key_pose(env, phone, _placing_yaw(env, phone, env.yaw(base)), (0.0, 0.0),
                                  env.position(base)[:2], z)
        yield Action(pos, top_down(yaw), True, True)

    def success(self, env):
        phone, base = self.state["phone"], self.state["base"]
        local = env.to_local(base, env.position(phone))
        turned = abs(_half_turn(env.yaw(phone) - env.yaw(base)))
        return bool(env.held() is None and np.linalg.norm(local[:2]) < self.CENTRED and turned < self.ALIGNED
                    and self.BASE[2] / 2 < local[2] < self.BASE[2] / 2 + self.PHONE[2] and env.tilt(phone) < 0.2)


class PutRubbishInBin(Task):
    """Put the named piece of rubbish in the bin, leaving the others (RLBench put_rubbish_in_bin,
    whose tomatoes are here the other two pieces)."""
    name, n_variations, max_steps = "put_rubbish_in_bin", 3, 9
    RUBBISH = ("crumpled paper", "empty can", "juice box")
    PAPER_RADIUS = 0.025  # m: a ball of paper
    CAN = (0.022, 0.075)  # m: radius, height, standing
    CARTON = (0.035, 0.05, 0.07)  # m: narrow side along its local x, standing
    GRASP_BELOW_TOP = 0.02  # m: a standing piece is held this far below its top, the palm above it
    BIN_INNER, BIN_HEIGHT, BIN_WALL = 0.14, 0.08, 0.008  # m
    DROP_CLEARANCE = 0.015  # m between the piece's bottom and the rim when it is let go
    COLORS = {"crumpled paper": (0.9, 0.9, 0.84, 1.0), "empty can": (0.75, 0.1, 0.1, 1.0),
              "juice box": (0.95, 0.7, 0.1, 1.0)}
    BIN_COLOR = (0.25, 0.45, 0.35, 1.0)

    def templates(self, variation):
        r = self.RUBBISH[variation]
        return [f"put the {r} in the bin", f"drop the {r} into the bin", f"throw the {r} away",
                f"pick up the {r} and leave it in the trash can",
                f"throw away the {r}, leaving any other objects alone"]

    def _piece(self, kind: str) -> tuple:
        """(link, height) of a piece of rubbish; its frame is at its centre."""
        if kind == "crumpled paper":
            shape = Shape("sphere", (self.PAPER_RADIUS,), rgba=self.COLORS[kind])
            return Link("base", [shape], 0.02, "item"), 2 * self.PAPER_RADIUS
        if kind == "empty can":
            return Link("base", [Shape("cylinder", self.CAN, rgba=self.COLORS[kind])], 0.03, "item"), self.CAN[1]
        return _box_link(self.CARTON, self.COLORS[kind], 0.05, "item"), self.CARTON[2]

    def _bin(self) -> list:
        n, h, w = self.BIN_INNER, self.BIN_HEIGHT, self.BIN_WALL
        shapes = [Shape("box", (n + 2 * w, n + 2 * w, w), (0, 0, w / 2), self.BIN_COLOR)]
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            size = (w, n + 2 * w, h) if sx else (n, w, h)
            shapes.append(Shape("box", size, (sx * (n + w) / 2, sy * (n + w) / 2, h / 2), self.BIN_COLOR))
        return [Link("base", shapes, 0.0, "bin")]

    def build(self, env, rng, variation):
        side = 1 if rng.random() < 0.5 else -1
        bin_xy = np.array([rng.uniform(0.56, 0.6), side * rng.uniform(0.08, 0.14)])
        self.state["bin"] = env.add("bin", self._bin(), (*bin_xy, 0.0), rng.uniform(-0.3, 0.3), fixed=True)
        # the pieces on the other side, where the bin does not hide them from the front camera
        y = sorted((-side * 0.02, -side * 0.24))
        spots = _sample_positions(rng, len(self.RUBBISH), (0.3, y[0]), (0.46, y[1]), 0.09)
        pieces, heights = [], []
        for kind, xy in zip(self.RUBBISH, spots):
            link, height = self._piece(kind)
            body = env.add(kind.replace(" ", "_"), [link], (*xy, height / 2), rng.uniform(-math.pi, math.pi),
                           graspable=True)
            if kind == "crumpled paper":
                env.p.changeDynamics(body, -1, rollingFriction=BasketballInHoop.ROLLING_FRICTION,
                                     spinningFriction=BasketballInHoop.ROLLING_FRICTION)
            pieces.append(body)
            heights.append(height)
        self.state["piece"], self.state["height"] = pieces[variation], heights[variation]
        return self.instruction(rng, variation)

    def expert(self, env):
        piece, height, kind = self.state["piece"], self.state["height"], self.RUBBISH[env.variation]

        def grasp_pose():
            p = env.position(piece)
            if kind == "crumpled paper":
                return (p[0], p[1], max(p[2], FINGERTIP_BELOW_EE + 0.003)), 0.0
            yaw = 0.0 if kind == "empty can" else _closing_yaw((math.cos(env.yaw(piece)), math.sin(env.yaw(piece))))
            return (p[0], p[1], p[2] + height / 2 - self.GRASP_BELOW_TOP), yaw
        yaw = yield from _grasp(env, piece, grasp_pose)
        grip = env.ee_position() - env.position(piece)
        b = env.position(self.state["bin"])
        z = self.BIN_HEIGHT + self.DROP_CLEARANCE + height / 2 + grip[2]
        yield Action((b[0] + grip[0], b[1] + grip[1], z), top_down(yaw), True, True)

    def success(self, env):
        local = env.to_local(self.state["bin"], env.position(self.state["piece"]))
        inside = np.all(np.abs(local[:2]) < self.BIN_INNER / 2) and local[2] < self.BIN_HEIGHT
        return bool(env.held() is None and inside)


class StackWine(Task):
    """Put the wine bottle in the named slot of the wine rack (RLBench stack_wine). The bottle
    goes in upright, into a crate-like rack, so a top-down grasp by the neck places it."""
    name, n_variations, max_steps = "stack_wine", 3, 9
    SLOTS = ("left", "middle", "right")  # the robot's left is +y
    BODY, NECK = (0.03, 0.11), (0.012, 0.05)  # m: radius, height of the bottle's body and neck
    FRAME_ABOVE_BOTTOM = 0.04  # m: the bottle's frame (its centre of mass: a full bottle is bottom-heavy)
    GRASP_BELOW_TOP = 0.02  # m: the fingers close on the neck this far below its top, the palm above it
    CELL, PLATE, WALL = (0.08, 0.01, 0.01)  # m: a slot's inside, the rack's floor and wall thickness
    WALL_HEIGHT = 0.05  # m above the floor; a carried bottle crosses at SAFE_Z 5 cm above the walls
    PLACE_CLEARANCE = 0.005  # m: the bottle is let go this far above the rack's floor
    BOTTLE_COLOR, RACK_COLOR = (0.15, 0.35, 0.15, 1.0), (0.6, 0.42, 0.25, 1.0)

    def templates(self, variation):
        s = self.SLOTS[variation]
        return [f"put the wine bottle in the {s} slot of the rack", f"stack the wine in the {s} slot",
                f"place the bottle of wine in the {s} compartment of the wine rack",
                f"grasp the bottle and put it away in the {s} slot"]

    def _bottle(self) -> Link:
        (r, h), (rn, hn), f = self.BODY, self.NECK, self.FRAME_ABOVE_BOTTOM
        return Link("base", [Shape("cylinder", (r, h), (0, 0, h / 2 - f), self.BOTTLE_COLOR),
                             Shape("cylinder", (rn, hn), (0, 0, h + hn / 2 - f), self.BOTTLE_COLOR)], 0.3, "bottle")

    def _slot_y(self, k: int) -> float:
        return (1 - k) * (self.CELL + self.WALL)

    def _rack(self) -> list:
        c, p, w, h = self.CELL, self.PLATE, self.WALL, self.WALL_HEIGHT
        length = 3 * c + 4 * w
        shapes = [Shape("box", (c + 2 * w, length, p), (0, 0, p / 2), self.RACK_COLOR)]
        shapes += [Shape("box", (w, length, h), (sx * (c + w) / 2, 0, p + h / 2), self.RACK_COLOR) for sx in (1, -1)]
        shapes += [Shape("box", (c, w, h), (0, y * (c + w), p + h / 2), self.RACK_COLOR)
                   for y in (-1.5, -0.5, 0.5, 1.5)]
        return [Link("base", shapes, 0.0, "rack")]

    def build(self, env, rng, variation):
        side = 1 if rng.random() < 0.5 else -1
        rack_xy = (rng.uniform(0.5, 0.55), side * rng.uniform(0.06, 0.1))
        self.state["rack"] = env.add("rack", self._rack(), (*rack_xy, 0.0), rng.uniform(-0.2, 0.2), fixed=True)
        bottle_xy = (rng.uniform(0.34, 0.44), -side * rng.uniform(0.12, 0.2))
        self.state["bottle"] = env.add("bottle", [self._bottle()], (*bottle_xy, self.FRAME_ABOVE_BOTTOM),
                                       graspable=True)
        return self.instruction(rng, variation)

    def _slot(self, env, k: int) -> np.ndarray:
        rack = self.state["rack"]
        y = env.yaw(rack)
        return env.position(rack)[:2] + self._slot_y(k) * np.array([-math.sin(y), math.cos(y)])

    def expert(self, env):
        bottle, rack = self.state["bottle"], self.state["rack"]
        neck = self.BODY[1] + self.NECK[1] - self.FRAME_ABOVE_BOTTOM - self.GRASP_BELOW_TOP

        def grasp_pose():
            p = env.position(bottle)
            return (p[0], p[1], p[2] + neck), _half_turn(env.yaw(rack))  # the hand lined up with the rack
        yaw = yield from _grasp(env, bottle, grasp_pose)
        grip = env.ee_position() - env.position(bottle)
        slot = self._slot(env, env.variation)
        z = self.PLATE + self.PLACE_CLEARANCE + self.FRAME_ABOVE_BOTTOM + grip[2]
        yield Action((slot[0] + grip[0], slot[1] + grip[1], z), top_down(yaw), True, True)

    def success(self, env):
        bottle, rack = self.state["bottle"], self.state["rack"]
        local = env.to_local(rack, env.position(bottle))
        in_slot = abs(local[0]) < self.CELL / 2 and abs(local[1] - self._slot_y(env.variation)) < self.CELL / 2
        standing = local[2] - self.FRAME_ABOVE_BOTTOM < self.PLATE + 0.01 and env.tilt(bottle) < 0.25
        return bool(env.held() is None and in_slot and standing)


class TurnOvenOn(Task):
    """Turn the named knob of the oven a quarter turn to on (RLBench turn_oven_on): the fingers
    close on the knob's grip and the wrist turns about the knob's hinge."""
    name, n_variations, max_steps = "turn_oven_on", 3, 12
    KNOBS = ("left", "middle", "right")  # the robot's left is +y
    OVEN = (0.2, 0.3, 0.1)  # m: depth (x), width (y), height; the knobs stand on its top, in front
    KNOB_X, KNOB_PITCH = -0.065, 0.1  # m: the knobs' row in the oven's frame
    HUB, GRIP = (0.022, 0.012), (0.045, 0.012, 0.025)  # m: the knob's base (radius, height), its grip bar
    GRASP_Z = 0.028  # m above the oven's top: the fingers close on the grip bar, the fingertips 3 mm above the hub
    ON = math.radians(60.0)  # of the hinge's quarter turn: on (success)
    FRICTION = 0.3  # N m at the hinge
    OVEN_COLOR, DOOR_COLOR, KNOB_COLOR = (0.85, 0.85, 0.87, 1.0), (0.15, 0.15, 0.18, 1.0), (0.25, 0.25, 0.28, 1.0)

    def templates(self, variation):
        k = self.KNOBS[variation]
        return [f"turn on the oven with the {k} knob", f"turn the {k} knob of the oven on",
                f"grip the {k} oven knob and turn it", f"switch the oven on using its {k} knob"]

    def _oven(self) -> list:
        d, w, h = self.OVEN
        body = [Shape("box", self.OVEN, (0, 0, h / 2), self.OVEN_COLOR),
                Shape("box", (0.004, w * 0.8, h * 0.6), (-d / 2 - 0.002, 0, h * 0.4), self.DOOR_COLOR, collide=False)]
        links = [Link("base", body, 0.0, "oven")]
        (r, hh), gh = self.HUB, self.GRIP[2]
        for k in range(len(self.KNOBS)):
            knob = [Shape("cylinder", (r, hh), (0, 0, hh / 2), self.KNOB_COLOR),
                    Shape("box", self.GRIP, (0, 0, hh + gh / 2), self.KNOB_COLOR)]
            links.append(Link(f"knob{k}", knob, 0.02, "handle", "revolute", "base",
                              (self.KNOB_X, (1 - k) * self.KNOB_PITCH, h), (0, 0, 1), (0.0, math.pi / 2)))
        return links

    def build(self, env, rng, variation):
        xy = (rng.uniform(0.56, 0.6), rng.uniform(-0.06, 0.06))
        body = env.add("oven", self._oven(), (*xy, 0.0), rng.uniform(-0.2, 0.2), fixed=True, disturbable=True)
        for k in range(len(self.KNOBS)):
            env.joint_friction(body, env.link(body, f"knob{k}"), self.FRICTION)
        self.state["oven"] = body
        return self.instruction(rng, variation)

    def _turned(self, env) -> float:
        oven = self.state["oven"]
        return env.joint_position(oven, env.link(oven, f"knob{env.variation}"))

    def _holding_grip(self, env, grasp_pos, grip_yaw: float) -> bool:
        """The closed fingers are on the knob's grip bar, across it (a rollback of the turn can leave them there)."""
        turned = abs(_half_turn(_ee_yaw(env) - grip_yaw))
        return (not env.robot.gripper_open and turned < REACH_ANGLE_TOLERANCE
                and float(np.linalg.norm(env.ee_position() - grasp_pos)) < REACH_TOLERANCE / 2)

    def expert(self, env):
        if self._turned(env) > self.ON:
            return
        oven = self.state["oven"]
        knob = env.link(oven, f"knob{env.variation}")
        pos = env.position(oven, knob) + (0.0, 0.0, self.GRASP_Z)
        grip_yaw = env.yaw(oven, knob)  # the bar lies along the knob's x: the closing axis is across it
        if not self._holding_grip(env, pos, grip_yaw):
            if not _hand_at(env, pos + (0.0, 0.0, PREGRASP_RISE), grip_yaw, True):
                yield Action(tuple(pos + (0.0, 0.0, PREGRASP_RISE)), top_down(grip_yaw), True, True)
            yield Action(tuple(pos), top_down(grip_yaw), False, True)
        on = env.yaw(oven) + math.pi / 2  # the bar's direction at the hinge's upper limit
        yield Action(tuple(pos), top_down(on), False, False)
        yield Action(tuple(pos), top_down(on), True, False)

    def success(self, env):
        return self._turned(env) > self.ON


# ----------------------------------------------------------------------------------------------
# The suite: TASKS by name, the instruction vocabulary
# ----------------------------------------------------------------------------------------------

TASKS = {cls.name: cls for cls in (CloseJar, OpenDrawer, SweepToDustpan, MeatOffGrill, TurnTap,
                                    SlideBlockToTarget, PutItemInDrawer, ReachAndDrag, PushButtons,
                                    StackBlocks, BasketballInHoop, ChangeClock, PhoneOnBase, PutRubbishInBin,
                                    StackWine, TurnOvenOn)}
def _words(text: str) -> list:
    return text.lower().translate(str.maketrans("", "", string.punctuation)).split()


def instruction_vocabulary(task_names=TASK_NAMES) -> list:
    """Every word any instruction template of these tasks can produce, lower-case, punctuation
    stripped, sorted. The default, Table 1's ten, is the vocabulary of the reference run."""
    words = set()
    for name in task_names:
        task = TASKS[name]()
        for v in range(task.n_variations):
            for t in task.templates(v):
                words.update(_words(t))
    return sorted(words)


# ----------------------------------------------------------------------------------------------
# Demos: expert keyframe transitions cached as compressed .npz, generated in worker processes
# ----------------------------------------------------------------------------------------------

_WORKER_ENVS = {}  # one env per (task, image size, views) in each worker process


def scene_flow(points: np.ndarray, link_ids: np.ndarray, frames: dict, next_frames: dict) -> np.ndarray:
    """Where each point's link carries it by the next observation, minus where it is: points
    [P,3] world, link_ids [P] (front_link_ids), the link frames of both observations
    (link_frames) -> [P,3]. Points on no link (the background) do not move."""
    flow = np.zeros_like(points, dtype=np.float64)
    for link in np.unique(link_ids):
        if int(link) not in frames:
            continue
        on = link_ids == link
        move = next_frames[int(link)] @ np.linalg.inv(frames[int(link)])  # [4,4] this link's motion
        flow[on] = points[on] @ move[:3, :3].T + move[:3, 3] - points[on]
    return flow


def run_expert_episode(env: _Env, seed: int, variation: int | None = None) -> dict | None:
    """One expert episode as stacked arrays (record_episode), or None if the expert failed."""
    obs = env.reset(seed, variation)
    plan = env.expert()
    episode = record_episode(env, obs, lambda obs, k: next(plan, None))
    return episode if env.success() and len(episode["action_position"]) else None


def record_episode(env: _Env, obs: dict, choose) -> dict:
    """Run an episode from `obs` (just reset), choose(obs, k) -> the Action of key pose k, or None
    to stop, for at most env.max_steps key poses; the key poses as stacked arrays
    (observation k before action k). front_flow[k] [H,W,3] is the true motion of each front
    pixel's point from observation k to k+1, and step_failed[k] says whether step k had an
    injected failure (step_failed): both privileged, for training the foresight, never a policy
    input."""
    obs = [obs]
    links = [(env.front_link_ids, env.link_frames())]
    actions, failed = [], []
    while (action := choose(obs[-1], len(actions))) is not None:
        o, info = env.step(action)
        actions.append(action)
        failed.append(step_failed(info))
        obs.append(o)
        links.append((env.front_link_ids, env.link_frames()))
        if info["timestep"] >= env.max_steps:
            break
    stack = lambda key, dtype: np.stack([o[key] for o in obs]).astype(dtype)  # noqa: E731
    H, W = obs[0]["depth"].shape[1:]
    flows = []
    for k in range(len(actions)):
        points = sgf.depth_to_points(torch.from_numpy(obs[k]["depth"][0]), env.cameras[0]).double().numpy()
        flows.append(scene_flow(points, links[k][0].reshape(-1), links[k][1], links[k + 1][1]).reshape(H, W, 3))
    return {
        "rgb": stack("rgb", np.uint8), "depth": stack("depth", np.float32), "seg": stack("seg", np.int16),
        "proprio": stack("proprio", np.float32), "gripper_pose": stack("gripper_pose", np.float32),
        "timestep": np.array([o["timestep"] for o in obs], np.int32),
        "action_position": np.array([a.position for a in actions], np.float32).reshape(-1, 3),
        "action_quaternion": np.array([a.quaternion for a in actions], np.float32).reshape(-1, 4),
        "action_gripper_open": np.array([a.gripper_open for a in actions], np.uint8),
        "action_avoid_collisions": np.array([a.avoid_collisions for a in actions], np.uint8),
        "front_flow": np.stack(flows).astype(np.float32) if flows else np.zeros((0, H, W, 3), np.float32),
        "step_failed": np.array(failed, np.uint8),
        "intrinsics": np.stack([c.K.numpy() for c in env.cameras]).astype(np.float32),
        "world_to_camera": np.stack([c.world_to_camera.numpy() for c in env.cameras]).astype(np.float32),
        "instruction": np.array(env.instruction), "task": np.array(env.name),
        "variation": np.array(env.variation), "seed": np.array(env.seed),
    }


DEMO_KEYS = ("rgb", "depth", "seg", "proprio", "gripper_pose", "timestep", "action_position", "action_quaternion",
             "action_gripper_open", "action_avoid_collisions", "front_flow", "step_failed", "intrinsics", "world_to_camera",
             "instruction", "task", "variation", "seed")  # what record_episode stores


def demo_path(cache_dir: str, task: str, split: str, seed: int) -> str:
    return os.path.join(cache_dir, task, f"{split}_{seed:06d}.npz")


class BrokenDemo(ValueError):
    """A cached demo that cannot be read: empty, cut short by a kill or a full disk, overwritten."""

    def __init__(self, path: str, reason: str):
        self.path, self.reason = path, reason
        super().__init__(f"{path} is not a readable demo ({reason}); delete it: train.py and "
                         f"tasks.generate_demos write the missing demos again")


def _demo_worker(job) -> tuple:
    """Run one episode in a worker and write it; returns (task, seed, kept, keyframes)."""
    task, seed, split, cache_dir, image_size, n_views = job
    torch.set_num_threads(1)  # each worker is one core
    key = (task, image_size, n_views)
    if key not in _WORKER_ENVS:
        _WORKER_ENVS[key] = make(task, image_size=image_size, n_views=n_views)
    demo = run_expert_episode(_WORKER_ENVS[key], seed)
    if demo is None:
        return task, seed, False, 0
    path = demo_path(cache_dir, task, split, seed)
    tmp = path + ".tmp.npz"  # never leave a half-written file under the final name
    np.savez_compressed(tmp, **demo)
    os.replace(tmp, path)
    return task, seed, True, len(demo["action_position"])


def generate_demos(task_names, n_per_task: int, cache_dir: str, split: str = "train", workers: int = 2,
                   image_size: int = 64, n_views: int = 4, overwrite: bool = False) -> dict:
    """Write n_per_task successful expert demos per task to cache_dir/{task}/{split}_{seed:06d}.npz.

    Episode i of a split uses seed SPLIT_SEEDS[split] + i; a seed whose expert fails is dropped
    (counted) and the next seed is tried, up to 3 n_per_task + 10 seeds. Files already there are
    kept and counted as skipped unless overwrite. Returns totals and per-task counts."""
    if split not in SPLIT_SEEDS:
        raise ValueError(f"unknown split {split!r}; valid: {list(SPLIT_SEEDS)}")
    task_names = [task_names] if isinstance(task_names, str) else list(task_names)
    for name in task_names:
        _check_task(name)
    counts = {name: {"kept": 0, "dropped": 0, "skipped": 0} for name in task_names}
    next_index = {name: 0 for name in task_names}
    max_tries = 3 * n_per_task + 10
    transitions, start = 0, time.time()

    def pending_jobs():
        jobs = []
        for name in task_names:
            os.makedirs(os.path.join(cache_dir, name), exist_ok=True)
            c = counts[name]
            while c["kept"] + c["skipped"] + sum(1 for j in jobs if j[0] == name) < n_per_task \
                    and next_index[name] < max_tries:
                seed = SPLIT_SEEDS[split] + next_index[name]
                next_index[name] += 1
                path = demo_path(cache_dir, name, split, seed)
                if not overwrite and os.path.exists(path):
                    problem = demo_problem(path)
                    if problem is None:
                        c["skipped"] += 1
                        continue
                    print(f"\n{path} is not a readable demo ({problem}); generating it again", file=sys.stderr)
                    os.remove(path)  # if the expert fails on this seed now, no broken file stays behind
                jobs.append((name, seed, split, cache_dir, image_size, n_views))
        return jobs

    jobs = pending_jobs()
    with Workers(workers) as pool:  # one set of workers for the first round and every round of replacements
        while jobs:
            for name, seed, kept, k in pool.run(_demo_worker, jobs):
                counts[name]["kept" if kept else "dropped"] += 1
                transitions += k
                done = sum(c["kept"] + c["skipped"] for c in counts.values())
                dropped = sum(c["dropped"] for c in counts.values())
                rate = transitions / max(time.time() - start, 1e-9)
                print(f"\rdemos {split}: {done}/{n_per_task * len(task_names)} kept, {dropped} dropped, "
                      f"{rate:.1f} transitions/s", end="", file=sys.stderr, flush=True)
            jobs = pending_jobs()  # replacements for dropped seeds
    print(file=sys.stderr)
    total = {k: sum(c[k] for c in counts.values()) for k in ("kept", "dropped", "skipped")}
    return {**total, "transitions": transitions, "seconds": time.time() - start, "per_task": counts}


def list_demos(cache_dir: str, task_names, split: str = "train") -> list:
    """Sorted paths of the cached demos of these tasks and split."""
    if split not in SPLIT_SEEDS:
        raise ValueError(f"unknown split {split!r}; valid: {list(SPLIT_SEEDS)}")
    task_names = [task_names] if isinstance(task_names, str) else list(task_names)
    paths = []
    for name in task_names:
        _check_task(name)
        folder = os.path.join(cache_dir, name)
        if os.path.isdir(folder):
            paths += [os.path.join(folder, f) for f in os.listdir(folder)
                      if f.startswith(split + "_") and f.endswith(".npz") and ".tmp" not in f]
    return sorted(paths)


def load_demo(path: str) -> dict:
    """A cached demo as a dict of arrays; `instruction` and `task` as str, `variation` and `seed` as
    int. A file that cannot be read raises BrokenDemo, naming it."""
    try:
        with np.load(path) as data:
            demo = {k: data[k] for k in data.files}  # reading each array checks its CRC
    except (EOFError, ValueError, zipfile.BadZipFile, zlib.error) as e:
        complete = zipfile.is_zipfile(path)  # the archive's index sits at its end: a cut file has none
        raise BrokenDemo(path, str(e) if complete else "empty, cut short or not an .npz file") from None
    missing = [k for k in DEMO_KEYS if k not in demo]
    if missing:
        raise BrokenDemo(path, f"it has no {', '.join(missing)}")
    for k in ("instruction", "task"):
        demo[k] = str(demo[k])
    for k in ("variation", "seed"):
        demo[k] = int(demo[k])
    return demo


def demo_problem(path: str) -> str | None:
    """Why the cached demo at `path` cannot be read (it is read in full), or None if it can."""
    try:
        load_demo(path)
    except BrokenDemo as e:
        return e.reason
    return None


# ----------------------------------------------------------------------------------------------
# Worker processes: in_processes and Workers, for demos, rollouts and evaluation episodes
# ----------------------------------------------------------------------------------------------

def in_processes(function, jobs: list, workers: int, ordered: bool = False) -> Iterator:
    """function(job) for each job, yielded as each finishes (in the jobs' order with `ordered`), in
    `workers` processes of their own (Workers); with one worker, here."""
    with Workers(workers) as pool:
        yield from pool.run(function, jobs, ordered=ordered)


class Workers:
    """`n` spawned worker processes (fresh interpreters: no forked PyBullet or torch state), started
    at the first job and kept for every batch of jobs run through them; with n <= 1 the jobs run
    here. The workers ignore Ctrl-C, which a terminal sends to its whole process group: the caller
    alone handles it. Leaving the `with` block, or a run early by a break or an exception, stops
    the jobs still running."""

    def __init__(self, n: int):
        self.n, self.pool, self.busy = n, None, False

    def __enter__(self) -> "Workers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Idle, the workers finish and exit; with jobs still running (a run left early), they are
        killed. Pool.terminate alone is not used on an idle pool: its teardown races with the
        workers' own exit and can hang (CPython issues 96995, 78178)."""
        if self.pool is not None:
            if self.busy:
                self.pool.terminate()
            else:
                self.pool.close()
            self.pool.join()
            self.pool, self.busy = None, False

    def start(self):
        if self.pool is None:
            default = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited by each worker from its first line
            try:
                self.pool = multiprocessing.get_context("spawn").Pool(self.n, initializer=_ignore_interrupts)
            finally:
                signal.signal(signal.SIGINT, default)
        return self.pool

    def run(self, function, jobs: list, ordered: bool = False, then=None) -> Iterator:
        """function(job) for each job, yielded as each finishes (in the jobs' order with `ordered`).
        then(result), when given, is called after each result is taken and returns the jobs that
        it lets start, run as if they had been in `jobs`: none waits for the others to end."""
        pending = list(jobs)
        if self.n <= 1:
            while pending:
                result = function(pending.pop(0))
                yield result
                pending += then(result) if then else []
            return
        if not pending:
            return
        finished = queue.SimpleQueue()  # filled by the pool's result thread

        def submit(more: list) -> int:
            for job in more:
                self.start().apply_async(function, (job,), callback=finished.put, error_callback=finished.put)
            return len(more)
        self.busy = True
        try:
            if ordered:
                assert then is None, "an ordered run takes no follow-up jobs"
                yield from self.start().imap(function, pending)
            else:
                running = submit(pending)
                while running:
                    result = finished.get()
                    if isinstance(result, BaseException):
                        raise result
                    yield result
                    running += submit(then(result) if then else []) - 1
        except BaseException:  # left early, by a break or an exception: cancel the jobs still running
            self.close()
            raise
        self.busy = False  # every result is in: the workers are idle


def _ignore_interrupts() -> None:
    """The pool's initializer, for a worker it starts later in place of one that died."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
