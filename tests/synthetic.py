"""A tiny synthetic demo in the format of tasks.load_demo, ray-cast analytically (no PyBullet).

The scene is a table top that fills the workspace's x-y extent at z = 0, a red box on it and a
blue spherical "gripper" that moves to each keyframe action's position, so consecutive clouds
really differ. Cameras come from look_at (below): camera 0 is the front camera, the others
are supervision views. Depth is camera z in metres; rays that miss everything read FAR_DEPTH,
which unprojects far outside the workspace.
"""
from __future__ import annotations

import math

import numpy as np
import torch

import sgf
import train

FAR_DEPTH = 5.0  # m, a miss: unprojects outside the workspace
TABLE, GRIPPER, BOX = 1, 2, 3  # semantic labels as tasks.SEMANTIC_CLASSES has them (table, robot, block); 0 = nothing hit
COLORS = {TABLE: (150, 130, 100), BOX: (210, 40, 40), GRIPPER: (40, 70, 220)}
BOX_MIN, BOX_MAX = np.array([0.42, -0.10, 0.0]), np.array([0.58, 0.06, 0.10])
GRIPPER_RADIUS = 0.05
INSTRUCTION = "pick up the red box"


def tiny_config(**overrides) -> sgf.Config:
    """The smallest sensible model. Gaussian scales are 4x the defaults because the images are
    4x coarser (16 px instead of 64 px over the same workspace), so that a Gaussian still spans
    about a pixel as it does at the default size."""
    values = dict(image_size=16, render_views=1, n_views=2, voxel_resolution=16, patch_size=4,
                  n_gaussians=96, encoder_channels=8, latent_dim=32, n_latents=8, n_layers=1,
                  hidden_dim=32, feature_dim=4, n_heads=2, min_scale=0.008, max_scale=0.12)
    values.update(overrides)
    return sgf.Config(**values)


def look_at(eye, target, up=(0.0, 0.0, 1.0), fov_deg: float = 60.0, width: int = 64,
            height: int = 64, dtype=torch.float32) -> sgf.Camera:
    """A camera at `eye` looking at `target`, vertical field of view `fov_deg`, centred pixels."""
    eye, target, up = (torch.as_tensor(v, dtype=torch.float64) for v in (eye, target, up))
    z = torch.nn.functional.normalize(target - eye, dim=0)  # forward
    x = torch.linalg.cross(z, torch.nn.functional.normalize(up, dim=0))
    if x.norm() < 1e-9:
        raise ValueError("up must not be parallel to the viewing direction")
    x = torch.nn.functional.normalize(x, dim=0)  # right
    y = torch.linalg.cross(z, x)  # down
    Rcw = torch.stack([x, y, z])  # rows: camera axes in world coordinates
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = Rcw
    T[:3, 3] = -Rcw @ eye
    f = height / 2 / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return sgf.Camera(K=K.to(dtype), world_to_camera=T.to(dtype), width=width, height=height)


def cameras(size: int = 16) -> list:
    """Front camera first, then two supervision views from the front-left and front-right."""
    target = (0.47, 0.0, 0.03)
    eyes = [(1.05, 0.0, 0.65), (0.95, 0.3, 0.7), (0.95, -0.3, 0.7)]
    return [look_at(eye, target, fov_deg=45.0, width=size, height=size, dtype=torch.float64)
            for eye in eyes]


def _rays(camera: sgf.Camera):
    """World ray origin [3] and directions [H*W,3] scaled so that t along them is camera z."""
    H, W = camera.height, camera.width
    K = camera.K.numpy()
    r, c = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    d_cam = np.stack([(c + 0.5 - K[0, 2]) / K[0, 0], (r + 0.5 - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    T = camera.world_to_camera.numpy()
    R, t = T[:3, :3], T[:3, 3]
    return -R.T @ t, d_cam.reshape(-1, 3) @ R  # rows: R^T d_cam


def ray_cast(camera: sgf.Camera, bounds, gripper: np.ndarray):
    """Render rgb [H,W,3] uint8, camera-z depth [H,W] float32 and labels [H,W] int16."""
    o, d = _rays(camera)
    n = d.shape[0]
    best = np.full(n, np.inf)
    label = np.zeros(n, dtype=np.int16)
    with np.errstate(divide="ignore", invalid="ignore"):
        # table top z = 0 over the workspace's x-y extent
        t = -o[2] / d[:, 2]
        p = o + t[:, None] * d
        hit = (t > 0) & (p[:, 0] >= bounds[0]) & (p[:, 0] <= bounds[3]) & (p[:, 1] >= bounds[1]) & (p[:, 1] <= bounds[4])
        closer = hit & (t < best)
        best[closer], label[closer] = t[closer], TABLE
        # axis-aligned box: slab test
        t1, t2 = (BOX_MIN - o) / d, (BOX_MAX - o) / d
        t_near, t_far = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        hit = (t_near <= t_far) & (t_near > 0)
        closer = hit & (t_near < best)
        best[closer], label[closer] = t_near[closer], BOX
        # sphere
        oc = o - gripper
        a = (d * d).sum(1)
        b = 2 * d @ oc
        disc = b * b - 4 * a * (oc @ oc - GRIPPER_RADIUS ** 2)
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        hit = (disc >= 0) & (t > 0)
        closer = hit & (t < best)
        best[closer], label[closer] = t[closer], GRIPPER
    depth = np.where(np.isfinite(best), best, FAR_DEPTH)
    rgb = np.zeros((n, 3), dtype=np.uint8)
    for k, colour in COLORS.items():
        rgb[label == k] = colour
    H, W = camera.height, camera.width
    return rgb.reshape(H, W, 3), depth.reshape(H, W).astype(np.float32), label.reshape(H, W)


def make_demo(size: int = 16, bounds=sgf.Config.bounds) -> dict:
    """A 3-keyframe demo dict with the keys and dtypes of tasks.load_demo."""
    cams = cameras(size)
    start = np.array([0.35, 0.18, 0.35])
    action_position = np.array([[0.50, -0.02, 0.25], [0.50, -0.02, 0.16], [0.66, 0.18, 0.30]], dtype=np.float32)
    yaws = [0.0, 30.0, -45.0]
    action_quaternion = np.stack([sgf.euler_to_quat(torch.tensor([180.0, 0.0, y], dtype=torch.float64)).numpy()
                                  for y in yaws]).astype(np.float32)
    start_quat = sgf.euler_to_quat(torch.tensor([180.0, 0.0, 90.0], dtype=torch.float64)).numpy()
    gripper_open = np.array([1, 0, 1])
    positions = np.concatenate([start[None], action_position])  # the gripper reaches each action
    quats = np.concatenate([start_quat[None], action_quaternion])
    frames = [[ray_cast(cam, bounds, p) for cam in cams] for p in positions]
    open_state = np.concatenate([[1], gripper_open]).astype(np.float32)
    return {
        "rgb": np.stack([[f[0] for f in views] for views in frames]),  # [K+1,V,H,W,3]
        "depth": np.stack([[f[1] for f in views] for views in frames]),  # [K+1,V,H,W]
        "seg": np.stack([[f[2] for f in views] for views in frames]),  # [K+1,V,H,W]
        "proprio": np.stack([open_state, 0.04 * open_state, 0.04 * open_state], 1).astype(np.float32),
        "gripper_pose": np.concatenate([positions, quats], 1).astype(np.float32),  # [K+1,7]
        "timestep": np.arange(len(positions)),
        "action_position": action_position,
        "action_quaternion": action_quaternion,
        "action_gripper_open": gripper_open.astype(np.float32),
        "action_avoid_collisions": np.array([1, 0, 0], dtype=np.float32),
        "step_failed": np.zeros(3, np.uint8),
        "intrinsics": np.stack([c.K.numpy() for c in cams]).astype(np.float32),
        "world_to_camera": np.stack([c.world_to_camera.numpy() for c in cams]).astype(np.float32),
        "instruction": np.array(INSTRUCTION),
        "task": "pick_box", "variation": 0, "seed": 0,
    }


def vocabulary() -> sgf.Vocabulary:
    return sgf.Vocabulary([INSTRUCTION, "push the button", "open the drawer"])


def batch_of(demo: dict, cfg: sgf.Config, vocab: sgf.Vocabulary, ks=(0, 1), augment=None) -> dict:
    """collate of make_example over transitions `ks`."""
    return train.collate([train.make_example(demo, k, cfg, vocab, augment) for k in ks])


def camera_points(depth: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """Every pixel of a camera-z depth image [H,W] -> world points [H*W,3], in float64 numpy
    (written out here rather than taken from sgf, to check sgf against)."""
    H, W = depth.shape
    r, c = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    z = depth.astype(np.float64)
    cam = np.stack([(c + 0.5 - K[0, 2]) / K[0, 0] * z, (r + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    T = np.linalg.inv(world_to_camera.astype(np.float64))
    return cam @ T[:3, :3].T + T[:3, 3]


def rotation_z(yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
