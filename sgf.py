"""sgf: self-correcting robot manipulation via Gaussian-splatted foresight, in one file.

Paper: S. Pan et al., "Self-Correcting Robot Manipulation via Gaussian-Splatted Foresight".
The pieces, in the order this file defines them:

- geometry: quaternions (w, x, y, z), PerAct's rotation bins, pinhole cameras (OpenCV convention),
  depth -> world point clouds, the 10-channel voxel grid;
- render_gaussians: differentiable alpha blending of 3D Gaussians, Eq. (2)-(3), with the
  original 3DGS rasteriser's rules (EWA projection, 0.99 alpha cap, 1/255 skip, 1e-4 stop);
- chamfer_distance: Eq. (8), exact and memory-bounded.

References: Kerbl et al. 2023, "3D Gaussian Splatting for Real-Time Radiance Field Rendering"
(3DGS); Zwicker et al. 2002, "EWA Splatting" (EWA); Jaegle et al. 2021, "Perceiver IO";
Shridhar et al. 2022, "Perceiver-Actor" (PerAct).

Read it top to bottom: every section uses only the ones above it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

# ----------------------------------------------------------------------------------------------
# Constants, each with its source
# ----------------------------------------------------------------------------------------------

MAX_ALPHA = 0.99  # 3DGS forward.cu: alpha = min(0.99, ...)
MIN_ALPHA = 1.0 / 255.0  # 3DGS: a contribution below 1/255 is skipped
MIN_TRANSMITTANCE = 1e-4  # 3DGS: a pixel stops before transmittance would fall below this
EWA_LOWPASS = 0.3  # 3DGS: low-pass filter added to the 2D covariance, in px^2 (EWA Eq. 31)
NEAR_Z = 0.01  # 3DGS: Gaussians at camera z <= 0.01 are dropped
FRUSTUM_CLAMP = 1.3  # 3DGS: x/z, y/z clamped to 1.3 x the half field of view when forming J
ROTATION_BINS = 72  # PerAct: 72 bins of 5 degrees per Euler axis
ROTATION_RESOLUTION = 360.0 / ROTATION_BINS  # degrees per bin


# ----------------------------------------------------------------------------------------------
# Input checks: every public function says which argument is wrong
# ----------------------------------------------------------------------------------------------

def _check(name: str, x: torch.Tensor, shape: tuple, finite: bool = True) -> None:
    """Raise ValueError unless `x` is a tensor of `shape` (None = any size) with finite values."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "[" + ",".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(x.shape)}")
    if finite and x.is_floating_point() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def _as_bounds(bounds, like: torch.Tensor) -> torch.Tensor:
    """Workspace bounds as a [2,3] tensor (min row, max row) on the device and dtype of `like`."""
    b = torch.as_tensor(bounds, dtype=like.dtype, device=like.device).reshape(-1)
    if b.numel() != 6:
        raise ValueError(f"bounds must hold 6 numbers (xyz min, xyz max), got {b.numel()}")
    b = b.reshape(2, 3)
    if not bool((b[1] > b[0]).all()):
        raise ValueError(f"bounds must have max > min on every axis, got {b.tolist()}")
    return b


# ----------------------------------------------------------------------------------------------
# Geometry: quaternions (w, x, y, z), rotation matrices act on column vectors
# ----------------------------------------------------------------------------------------------

def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """[...,4] -> unit quaternions [...,4]."""
    return q / q.norm(dim=-1, keepdim=True)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of [...,4] quaternions: the rotation b first, then a."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """[...,4] quaternions (normalised here) -> [...,3,3] rotation matrices."""
    w, x, y, z = quat_normalize(q).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """[...,3,3] rotation matrices -> [...,4] unit quaternions with w >= 0 (Shepperd's method)."""
    m = R.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # four candidate solutions; take the one with the largest, best-conditioned denominator
    cand = torch.stack([
        torch.stack([1 + trace, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
        torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], m[:, 1, 2] + m[:, 2, 1]], -1),
        torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1),
    ], dim=1)  # (B, 4 candidates, 4)
    diag = torch.stack([1 + trace, 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                        1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1)
    best = diag.argmax(dim=-1)  # (B,)
    q = cand[torch.arange(m.shape[0], device=R.device), best]  # (B, 4)
    q = quat_normalize(q)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


def euler_to_quat(euler: torch.Tensor) -> torch.Tensor:
    """[...,3] extrinsic xyz Euler angles in degrees (R = Rz Ry Rx, scipy's 'xyz') -> [...,4]."""
    half = torch.deg2rad(euler) / 2
    cx, cy, cz = half.cos().unbind(-1)
    sx, sy, sz = half.sin().unbind(-1)
    qx = torch.stack([cx, sx, torch.zeros_like(sx), torch.zeros_like(sx)], -1)
    qy = torch.stack([cy, torch.zeros_like(sy), sy, torch.zeros_like(sy)], -1)
    qz = torch.stack([cz, torch.zeros_like(sz), torch.zeros_like(sz), sz], -1)
    return quat_multiply(qz, quat_multiply(qy, qx))


def quat_to_euler(q: torch.Tensor) -> torch.Tensor:
    """[...,4] -> [...,3] extrinsic xyz Euler angles in degrees, each in [-180, 180]."""
    R = quat_to_matrix(q)
    sin_y = (-R[..., 2, 0]).clamp(-1.0, 1.0)
    y = torch.asin(sin_y)
    gimbal = sin_y.abs() > 1 - 1e-9
    x = torch.where(gimbal, torch.zeros_like(y), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    z = torch.where(gimbal, torch.atan2(-R[..., 0, 1], R[..., 1, 1]), torch.atan2(R[..., 1, 0], R[..., 0, 0]))
    return torch.rad2deg(torch.stack([x, y, z], -1))


def discretize_rotation(q: torch.Tensor) -> torch.Tensor:
    """[...,4] quaternions -> [...,3] long bin indices in [0, 72) per Euler axis (PerAct)."""
    euler = quat_to_euler(q) + 180.0  # [0, 360]
    bins = torch.round(euler / ROTATION_RESOLUTION).long()
    return bins % ROTATION_BINS  # 360 degrees is bin 0 again


def undiscretize_rotation(bins: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """[...,3] bin indices -> [...,4] quaternions at the bin centres."""
    return euler_to_quat(bins.to(dtype) * ROTATION_RESOLUTION - 180.0)


# ----------------------------------------------------------------------------------------------
# Geometry: cameras (OpenCV: x right, y down, z forward; pixel (r, c) centred at (c+.5, r+.5))
# ----------------------------------------------------------------------------------------------

@dataclass
class Camera:
    K: torch.Tensor  # [3,3] intrinsics in pixels
    world_to_camera: torch.Tensor  # [4,4] rigid transform, OpenCV camera frame
    width: int
    height: int

    def __post_init__(self):
        _check("K", self.K, (3, 3))
        _check("world_to_camera", self.world_to_camera, (4, 4))
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"width and height must be positive, got {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)

    @property
    def camera_to_world(self) -> torch.Tensor:
        return torch.linalg.inv(self.world_to_camera)

    def to(self, device=None, dtype=None) -> "Camera":
        return Camera(K=self.K.to(device=device, dtype=dtype),
                      world_to_camera=self.world_to_camera.to(device=device, dtype=dtype),
                      width=self.width, height=self.height)

    @staticmethod
    def from_pybullet(view_matrix, projection_matrix, width: int, height: int,
                      dtype=torch.float32) -> "Camera":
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
        return Camera(K=K.to(dtype), world_to_camera=(flip @ view).to(dtype), width=width, height=height)

    @staticmethod
    def look_at(eye, target, up=(0.0, 0.0, 1.0), fov_deg: float = 60.0, width: int = 64,
                height: int = 64, dtype=torch.float32) -> "Camera":
        """A camera at `eye` looking at `target`, vertical field of view `fov_deg`, centred pixels."""
        eye, target, up = (torch.as_tensor(v, dtype=torch.float64) for v in (eye, target, up))
        z = F.normalize(target - eye, dim=0)  # forward
        x = torch.linalg.cross(z, F.normalize(up, dim=0))
        if x.norm() < 1e-9:
            raise ValueError("up must not be parallel to the viewing direction")
        x = F.normalize(x, dim=0)  # right
        y = torch.linalg.cross(z, x)  # down
        Rcw = torch.stack([x, y, z])  # rows: camera axes in world coordinates
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3] = Rcw
        T[:3, 3] = -Rcw @ eye
        f = height / 2 / math.tan(math.radians(fov_deg) / 2)
        K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
        return Camera(K=K.to(dtype), world_to_camera=T.to(dtype), width=width, height=height)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a [4,4] rigid transform to [N,3] points."""
    return points @ T[:3, :3].T + T[:3, 3]


def pybullet_depth_to_metric(depth_buffer: torch.Tensor, projection_matrix) -> torch.Tensor:
    """PyBullet's non-linear [0,1] depth buffer [H,W] -> camera z in metres [H,W]."""
    proj = torch.tensor(projection_matrix, dtype=torch.float64).reshape(4, 4).T
    near = proj[2, 3] / (proj[2, 2] - 1)  # OpenGL perspective matrix entries
    far = proj[2, 3] / (proj[2, 2] + 1)
    d = depth_buffer.to(torch.float64)
    z = far * near / (far - (far - near) * d)
    return z.to(depth_buffer.dtype if depth_buffer.is_floating_point() else torch.float32)


def depth_to_points(depth: torch.Tensor, camera: Camera) -> torch.Tensor:
    """Unproject a camera-z depth image [H,W] to world points [H*W,3], row-major pixel order."""
    _check("depth", depth, (camera.height, camera.width))
    H, W = depth.shape
    r, c = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    K = camera.K.to(depth)
    x = (c + 0.5 - K[0, 2]) / K[0, 0] * depth  # [H,W]
    y = (r + 0.5 - K[1, 2]) / K[1, 1] * depth
    cam = torch.stack([x, y, depth], -1).reshape(-1, 3)  # [H,W,3] -> [H*W,3]
    return transform_points(camera.camera_to_world.to(depth), cam)


def in_bounds(points: torch.Tensor, bounds) -> torch.Tensor:
    """[N,3] -> [N] bool: min <= p < max on every axis."""
    _check("points", points, (None, 3))
    b = _as_bounds(bounds, points)
    return ((points >= b[0]) & (points < b[1])).all(-1)


# ----------------------------------------------------------------------------------------------
# Geometry: the voxel grid (PerAct's 10 channels)
# ----------------------------------------------------------------------------------------------

VOXEL_CHANNELS = 10  # mean xyz (3), mean rgb (3), normalised voxel index (3), occupancy (1)


def point_to_voxel(points: torch.Tensor, bounds, resolution: int) -> torch.Tensor:
    """[...,3] world points -> [...,3] long voxel indices (clamped into the grid)."""
    b = _as_bounds(bounds, points)
    idx = torch.floor((points - b[0]) / (b[1] - b[0]) * resolution).long()
    return idx.clamp(0, resolution - 1)


def voxel_to_point(index: torch.Tensor, bounds, resolution: int, dtype=torch.float32) -> torch.Tensor:
    """[...,3] voxel indices -> [...,3] world points at the voxel centres."""
    b = _as_bounds(bounds, torch.empty(0, dtype=dtype, device=index.device))
    return b[0] + (index.to(dtype) + 0.5) * (b[1] - b[0]) / resolution


def voxelize(points: torch.Tensor, colors: torch.Tensor, bounds, resolution: int) -> torch.Tensor:
    """Points [P,3] with colours [P,3] -> PerAct's voxel grid [10,R,R,R] (axes x, y, z).

    Channels: mean xyz of the points in each voxel, their mean rgb, the voxel's index divided by
    R-1 (on every voxel, occupied or not), occupancy. Points outside `bounds` are ignored.
    """
    _check("points", points, (None, 3))
    _check("colors", colors, (points.shape[0], 3))
    if int(resolution) <= 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    R = int(resolution)
    keep = in_bounds(points, bounds)
    p, c = points[keep], colors[keep].to(points.dtype)
    ijk = point_to_voxel(p, bounds, R)  # [P',3]
    flat = (ijk[:, 0] * R + ijk[:, 1]) * R + ijk[:, 2]  # [P']
    sums = torch.zeros(R ** 3, 7, dtype=points.dtype, device=points.device)
    sums.index_add_(0, flat, torch.cat([p, c, torch.ones_like(p[:, :1])], 1))  # xyz, rgb, count
    count = sums[:, 6:7]
    means = sums[:, :6] / count.clamp(min=1)  # [R^3,6]
    occupancy = (count > 0).to(points.dtype)
    grid = torch.cat([means, occupancy], 1).T.reshape(7, R, R, R)  # [R^3,7] -> [7,R,R,R]
    axis = torch.arange(R, dtype=points.dtype, device=points.device) / max(R - 1, 1)
    index = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"))  # [3,R,R,R]
    return torch.cat([grid[:6], index, grid[6:]], 0)  # [10,R,R,R]
