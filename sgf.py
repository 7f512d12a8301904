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


# ----------------------------------------------------------------------------------------------
# Renderer: Eq. (2)-(3), alpha blending of projected 3D Gaussians with the rules of 3DGS
# ----------------------------------------------------------------------------------------------
#
# Eq. (2) as printed multiplies (1 - w_j) over all N Gaussians; it must run over the Gaussians in
# front of i, sorted by depth, as in 3DGS: C = sum_i c_i alpha_i prod_{j<i} (1 - alpha_j).
#
# Speed: a Gaussian can only reach pixels where its alpha is >= 1/255, i.e. where its Mahalanobis
# distance is <= sqrt(2 ln(255 o)) <= 3.33. We enumerate exactly those (Gaussian, pixel) pairs
# from each Gaussian's bounding box, sort them once by (pixel, depth) and blend each pixel's list
# with segmented sums. Cost follows the number of overlaps, not N x pixels.

def covariance_3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Sigma = R S S^T R^T (3DGS Eq. 6) from [N,4] quaternions and [N,3] standard deviations."""
    RS = quat_to_matrix(quats) * scales[:, None, :]  # [N,3,3]: columns of R scaled by s
    return RS @ RS.transpose(1, 2)


def project_gaussians(means: torch.Tensor, Sigma: torch.Tensor, camera: Camera):
    """World Gaussians -> camera z [N], pixel means [N,2] and 2D covariances [N,2,2] (EWA)."""
    T = camera.world_to_camera.to(means)
    K = camera.K.to(means)
    W = T[:3, :3]
    t = transform_points(T, means)  # [N,3] camera frame
    x, y, z = t.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    uv = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)  # the mean projects unclamped
    lim_x = FRUSTUM_CLAMP * camera.width / (2 * fx)
    lim_y = FRUSTUM_CLAMP * camera.height / (2 * fy)
    tx = torch.clamp(x / z, -lim_x, lim_x) * z
    ty = torch.clamp(y / z, -lim_y, lim_y) * z
    zeros = torch.zeros_like(z)
    J = torch.stack([fx / z, zeros, -fx * tx / (z * z),
                     zeros, fy / z, -fy * ty / (z * z)], -1).reshape(-1, 2, 3)  # EWA Eq. 29
    JW = J @ W  # [N,2,3]
    Sigma2d = JW @ Sigma @ JW.transpose(1, 2)  # [N,2,2], EWA Eq. 31 / 3DGS Eq. 5
    Sigma2d = Sigma2d + EWA_LOWPASS * torch.eye(2, dtype=means.dtype, device=means.device)
    return z, uv, Sigma2d


def _check_gaussians(means, quats, scales, opacities, colors, features):
    _check("means", means, (None, 3))
    N = means.shape[0]
    _check("quats", quats, (N, 4))
    _check("scales", scales, (N, 3))
    _check("opacities", opacities, (N,))
    _check("colors", colors, (N, None))
    if features is not None:
        _check("features", features, (N, None))
    if N and not bool((scales > 0).all()):
        raise ValueError("scales must be positive (they are standard deviations)")
    if N and not bool(((opacities >= 0) & (opacities <= 1)).all()):
        raise ValueError("opacities must lie in [0, 1]")
    if N and not bool((quats.norm(dim=-1) > 0).all()):
        raise ValueError("quats must be non-zero")


def _overlaps(uv: torch.Tensor, Sigma2d: torch.Tensor, opacities: torch.Tensor, width: int, height: int):
    """(gaussian, pixel) index pairs for every pixel centre inside each Gaussian's exact
    alpha >= 1/255 bounding box. Integer work only: nothing here needs a gradient."""
    with torch.no_grad():
        r2 = 2 * torch.log((255.0 * opacities).clamp(min=1.0))  # squared Mahalanobis radius
        ext = torch.sqrt(r2[:, None] * torch.diagonal(Sigma2d, dim1=1, dim2=2))  # [N,2] half box
        lo = torch.ceil(uv - ext - 0.5).clamp(min=0)  # first pixel index whose centre is inside
        hi = torch.floor(uv + ext - 0.5)
        hi = torch.minimum(hi, torch.tensor([width - 1, height - 1], dtype=hi.dtype, device=hi.device))
        size = (hi - lo + 1).clamp(min=0)
        size = torch.where((r2 > 0)[:, None], size, torch.zeros_like(size)).long()  # [N,2] (w, h)
        count = size[:, 0] * size[:, 1]  # [N]
        gid = torch.repeat_interleave(torch.arange(uv.shape[0], device=uv.device), count)  # [P]
        start = torch.cumsum(count, 0) - count
        local = torch.arange(gid.shape[0], device=uv.device) - start[gid]
        col = lo[gid, 0].long() + local % size[gid, 0]
        row = lo[gid, 1].long() + local // size[gid, 0]
        return gid, row * width + col


def render_gaussians(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                     opacities: torch.Tensor, colors: torch.Tensor, camera: Camera,
                     features: torch.Tensor | None = None) -> dict:
    """Render N Gaussians into `camera` on a black background.

    means [N,3] world, quats [N,4] (w,x,y,z; normalised here), scales [N,3] standard deviations,
    opacities [N] in [0,1], colors [N,C], features [N,F] or None.
    Returns rgb [H,W,C], alpha [H,W] (sum of blend weights), depth [H,W] (sum of z_i w_i, not
    divided by alpha) and, with features, features [H,W,F]. Differentiable in every tensor input.
    """
    _check_gaussians(means, quats, scales, opacities, colors, features)
    H, W = camera.height, camera.width
    C = colors.shape[1]
    dtype, device = means.dtype, means.device

    # Drop Gaussians at camera z <= 0.01 (3DGS in_frustum); sort the rest once, front to back.
    z_all = transform_points(camera.world_to_camera.to(means), means.detach())[:, 2]
    keep = torch.nonzero(z_all > NEAR_Z).squeeze(1)  # [N']
    keep = keep[torch.argsort(z_all[keep], stable=True)]  # from here on, index = depth rank
    z, uv, Sigma2d = project_gaussians(means[keep], covariance_3d(quats[keep], scales[keep]), camera)
    o = opacities[keep].to(dtype)
    values = [colors[keep].to(dtype), z[:, None]]  # everything is blended with the same weights
    if features is not None:
        values.append(features[keep].to(dtype))
    values = torch.cat(values, 1)  # [N', C+1+F]

    # Exact overlaps, then the alpha of each pair: Eq. (2)'s omega, with 3DGS's cap and skip.
    gid, pix = _overlaps(uv.detach(), Sigma2d.detach(), o.detach(), W, H)  # [P], [P]
    conic = torch.linalg.inv(Sigma2d)  # [N',2,2]
    centre = torch.stack([(pix % W).to(dtype) + 0.5, (pix // W).to(dtype) + 0.5], -1)  # [P,2]
    d = centre - uv[gid]  # [P,2]
    cg = conic[gid]  # [P,2,2]
    power = -0.5 * (cg[:, 0, 0] * d[:, 0] ** 2 + (cg[:, 0, 1] + cg[:, 1, 0]) * d[:, 0] * d[:, 1]
                    + cg[:, 1, 1] * d[:, 1] ** 2)
    alpha = torch.clamp(o[gid] * torch.exp(power), max=MAX_ALPHA)  # [P]
    visible = alpha.detach() >= MIN_ALPHA  # a skipped pair changes nothing, so drop it here
    gid, pix, alpha = gid[visible], pix[visible], alpha[visible]

    # Group the pairs by pixel, each pixel's list in depth order (gid is the depth rank).
    by_pixel = torch.argsort(pix * max(keep.shape[0], 1) + gid)
    gid, pix, alpha = gid[by_pixel], pix[by_pixel], alpha[by_pixel]

    # Transmittance in front of each pair, T_i = prod_{j<i} (1 - alpha_j) over the same pixel, as
    # a segmented sum of logs (float64: the running sum spans all pixels).
    log_keep = torch.log1p(-alpha.double())  # [P]
    before = torch.cumsum(log_keep, 0) - log_keep  # exclusive running sum over all pairs
    first = torch.ones_like(pix, dtype=torch.bool)
    first[1:] = pix[1:] != pix[:-1]
    seg_start = torch.cummax(torch.where(first, torch.arange(pix.shape[0], device=device), 0), 0).values
    T_before = torch.exp(before - before[seg_start]).to(dtype)  # [P]
    T_after = T_before * (1 - alpha)
    # A pixel stops before the Gaussian that would bring T below 1e-4: T only falls along a
    # pixel's list, so masking every pair past that point is the same as stopping.
    weight = alpha * T_before * (T_after.detach() >= MIN_TRANSMITTANCE)  # Eq. (2): omega_i prod (1 - omega_j)

    out = torch.zeros(H * W, values.shape[1], dtype=dtype, device=device)
    out = out.index_add(0, pix, weight[:, None] * values[gid])  # [H*W, C+1+F], Eq. (2)-(3)
    acc = torch.zeros(H * W, dtype=dtype, device=device).index_add(0, pix, weight)  # [H*W]
    out = out.reshape(H, W, -1)  # [H*W,C+1+F] -> [H,W,C+1+F]
    result = {"rgb": out[..., :C], "depth": out[..., C], "alpha": acc.reshape(H, W)}
    if features is not None:
        result["features"] = out[..., C + 1:]
    return result


# ----------------------------------------------------------------------------------------------
# Chamfer distance: Eq. (8)
# ----------------------------------------------------------------------------------------------

CHAMFER_CHUNK_ELEMENTS = 2 ** 22  # ~16 MB of float32 distances per nearest-neighbour chunk


def _nearest(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """For each row of x [N,3] the index of its nearest row of y [M,3], in chunks of x."""
    with torch.no_grad():
        y2 = (y * y).sum(1)  # [M]
        step = max(1, CHAMFER_CHUNK_ELEMENTS // max(y.shape[0], 1))
        out = []
        for chunk in x.split(step):
            # |a-b|^2 = |a|^2 - 2 a.b + |b|^2; |a|^2 is constant per row, so it cannot move argmin
            out.append((y2[None, :] - 2 * chunk @ y.T).argmin(1))  # [c,M] -> [c]
        return torch.cat(out)


def chamfer_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. (8): mean_x min_y |x-y|^2 + mean_y min_x |x-y|^2 for clouds x [N,3], y [M,3].

    Exact and differentiable (the gradient flows through the nearest pair, as for min); memory is
    O(chunk) rather than O(N M).
    """
    _check("x", x, (None, 3))
    _check("y", y, (None, 3))
    if x.shape[0] == 0 or y.shape[0] == 0:
        raise ValueError(f"chamfer_distance needs non-empty clouds, got x {list(x.shape)} and y {list(y.shape)}")
    x_to_y = ((x - y[_nearest(x, y)]) ** 2).sum(1).mean()
    y_to_x = ((y - x[_nearest(y, x)]) ** 2).sum(1).mean()
    return x_to_y + y_to_x
