"""sgf: self-correcting robot manipulation via Gaussian-splatted foresight, in one file.

Paper: S. Pan et al., "Self-Correcting Robot Manipulation via Gaussian-Splatted Foresight".
The file follows the paper's method section: "Foresight-driven self-correction" (Eq. 1-8), then
"Foresight-driven self-correcting manipulation" (Eq. 9-11) and Algorithm 1, after the geometry they
use (OpenCV pinhole cameras, the workspace bounds) and Config (every size, the paper's value beside
the CPU default); quaternions sit beside f_reg, PerAct's voxel grid and rotation bins beside f_sem
and f_action, each constant beside its user; the default d, not in the paper, beside Eq. (8). Each
section uses only those above it, apart from the plumbing at the end: the input checks (every public
function names the argument that is wrong, Config its field) and the exact nearest-neighbour search
behind chamfer_distance. Phase 3, not in the paper either, lives in train.py.

Reading path (search for the name, or for "Eq. (n)"):
  Eq. (1)      Omega = f_reg(z)                  class GaussianRegressor
  Eq. (2)-(3)  alpha-blended colour and feature  def render_gaussians (the rules of 3DGS's rasteriser)
  Eq. (4)      l_cur                             def current_scene_loss (psi: SegmentationFeatures,
                                                 a stand-in for Stable Diffusion features)
  Eq. (5)-(6)  Omega+ = f_predict(Omega, a)      class ForesightPredictor
  Eq. (7)      l_pre                             def future_scene_loss
  Eq. (8)      d = D(mu+, P)                     def chamfer_distance
  Eq. (9)      z = f_sem(o)                      class VoxelEncoder (o: def voxelize)
  Eq. (10)     a = f_action(z, q, p)             class ActionTransformer (q: Vocabulary and
                                                 LanguageEncoder, stand-ins for CLIP; l_action)
  Eq. (11)     l_total, two phases               def total_loss, ForesightPolicy.losses
  Algorithm 1  detect and roll back              def self_correcting_step (its lines numbered 1-17)
Names: the paper's f_cur / f_pre in Algorithm 1 are f_reg / f_predict here; o is the
observation and d the distance, as in the paper.

References: Kerbl et al. 2023, "3D Gaussian Splatting for Real-Time Radiance Field Rendering"
(3DGS); Zwicker et al. 2002, "EWA Splatting" (EWA); Jaegle et al. 2021, "Perceiver IO";
Shridhar et al. 2022, "Perceiver-Actor" (PerAct).
"""
from __future__ import annotations

import functools
import math
import operator
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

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
        _check("K", self.K, (3, 3), floating=True)
        _check("world_to_camera", self.world_to_camera, (4, 4), like=("K", self.K))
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


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a [4,4] rigid transform to [N,3] points."""
    _check("points", points, (None, 3), finite=False, floating=True)  # on the hot path: no sync
    _check("T", T, (4, 4), finite=False, like=("points", points))
    return points @ T[:3, :3].T + T[:3, 3]


def depth_to_points(depth: torch.Tensor, camera: Camera) -> torch.Tensor:
    """Unproject a camera-z depth image [H,W] to world points [H*W,3], row-major pixel order."""
    _check_camera(camera)
    _check("depth", depth, (camera.height, camera.width), floating=True)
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
    _check("points", points, (None, 3), floating=True)  # integer points would round the bounds
    b = _as_bounds(bounds, points)
    return ((points >= b[0]) & (points < b[1])).all(-1)


def workspace_cloud(depth: torch.Tensor, camera: Camera, bounds, aug: torch.Tensor | None = None) -> tuple:
    """Depth [H,W] -> (every pixel's world point [H*W,3], moved by `aug` [4,4] if given; [H*W] inside bounds)."""
    points = depth_to_points(depth, camera)
    if aug is not None:
        points = transform_points(aug, points)
    return points, in_bounds(points, bounds)


# ----------------------------------------------------------------------------------------------
# Configuration: CPU defaults, the paper's values beside them
# ----------------------------------------------------------------------------------------------

@dataclass
class Config:
    """Every size and weight; the paper's value beside the CPU default (why each differs:
    docs/design.md, "Config: why each default")."""
    # observation and scene
    image_size: int = 64  # paper: 128 (front RGB-D camera)
    n_views: int = 4  # supervision views M; paper: 20
    render_views: int = 1  # of the M views, how many are rendered per example and iteration
    bounds: tuple = (0.10, -0.32, -0.01, 0.74, 0.32, 0.63)  # workspace (xyz min, xyz max), m = tasks.WORKSPACE_BOUNDS
    voxel_resolution: int = 32  # paper: 100
    n_gaussians: int = 2048  # N, also the points of the cloud; paper: 16384
    # f_sem, f_action
    encoder_channels: int = 32  # f_sem's feature channels C (not given in the paper)
    patch_size: int = 4  # 32^3 voxels -> 8^3 = 512 tokens; PerAct: 5 (100^3 -> 20^3)
    n_latents: int = 64  # paper (PerAct): 2048
    latent_dim: int = 128  # paper (PerAct): 512
    n_layers: int = 4  # self-attention layers of f_action; paper (PerAct): 6
    n_heads: int = 4  # attention heads (not given in the paper)
    max_tokens: int = 20  # instruction length (the longest template has 17 words); PerAct: 77 CLIP tokens
    color_prior: bool = True  # colour words carry their palette RGB, f_sem sees where it is (PALETTE); PerAct: CLIP
    proprio_dim: int = 4  # gripper open, two finger positions, timestep
    timestep_scale: float = 0.1  # proprio timestep = keyframes executed x this
    rotation_bins: int = 72  # per Euler axis, 5 degrees each (paper, PerAct)
    # f_reg, f_predict
    feature_dim: int = 8  # semantic feature h per Gaussian, psi's embedding (paper: Stable Diffusion features)
    n_semantic_classes: int = 32  # labels the psi stand-in embeds
    hidden_dim: int = 64  # f_reg's and f_predict's MLP width (not given in the paper)
    min_scale: float = 0.002  # m; Gaussian standard deviations stay in [min, max]
    max_scale: float = 0.012  # m, about a pixel at 0.8 m
    max_offset: float = 0.005  # m; a Gaussian's mean stays this close to its point
    residual_bound: float = 0.01  # m: f_predict's residual offset delta_i stays this small (pushes, settling)
    # phase 3 (not in the paper): f_predict alone, on the frozen final features
    foresight_iterations: int = 4500  # Adam steps (0: no phase 3)
    foresight_rollouts: int = 10  # the policy's own episodes per task, clean and again with injected failures
    foresight_batch: int = 8  # transitions per phase-3 step
    foresight_lr: float = 1e-3  # Adam, cosine
    lambda_still: float = 1.0  # weight of mean |delta_i|^2 (m^2) beside the per-class Chamfer
    lambda_flow: float = 1.0  # weight of |Delta mu_i - the true motion of its point|^2 (m^2)
    # losses, Eq. (4), (7), (11); the paper gives no value for the four lambdas
    background: float = 1.0  # the simulator's clear colour (white); renders are composited over it
    lambda_cur: float = 1.0  # Eq. (11)
    lambda_pre: float = 1.0  # Eq. (11)
    lambda_sem: float = 0.1  # Eq. (4)
    lambda_p: float = 100.0  # Eq. (7); Chamfer is in m^2: 1 cm^2 -> 0.01
    # action targets (PerAct: one-hot; RVT: a Gaussian-smoothed translation heatmap)
    trans_sigma: float = 1.0  # voxels; the translation target is exp(-d^2 / 2 sigma^2), 0 = one-hot
    rot_sigma: float = 1.0  # bins; the same for each Euler angle's 72 bins (circular), 0 = one-hot
    # optimisation (paper: LAMB, lr 5e-4, cosine, batch 2, 300k iterations, 3000 in phase 1)
    lr: float = 5e-3  # paper: 5e-4
    warmup_fraction: float = 0.05  # linear warm-up over this share of the iterations, then cosine (not in the paper)
    weight_decay: float = 1e-6  # not given in the paper
    grad_clip: float = 1.0  # global gradient norm clip (0: none; not in the paper)
    bfloat16: bool = True  # training's f_sem and f_action under bfloat16 autocast; weights, losses, renders float32
    batch_size: int = 4  # paper: 2; split over train.py's two processes
    iterations: int = 8000  # paper: 300000
    phase1_fraction: float = 0.8  # paper: 3000 / 300000
    # SE(3) augmentation (PerAct: +-0.125 m, +-45 deg yaw over a 1 m workspace)
    aug_translation: float = 0.03  # m, uniform in [-a, a] along x and y
    aug_yaw: float = 10.0  # degrees, uniform in [-a, a] about the workspace centre
    aug_red_blue: float = 0.5  # share of examples whose painted objects and colour words swap red and blue
    # Algorithm 1
    rollback_noise: float = 0.001  # eps ~ N(0, 1) x 0.001 on the position (paper)
    tau: float = 0.0004  # Eq. (8)'s threshold, m^2 (paper: 0.40, units not given), for --detector eq8 without
    # validation episodes (evaluate.py sets tau from them otherwise)
    max_rollbacks: int = 3  # per episode (not in the paper); Algorithm 1 itself rolls back at most once per step

    def __post_init__(self):
        _check_config(self)  # the rules are with the other input checks, at the end of the file


# ----------------------------------------------------------------------------------------------
# f_reg, Eq. (1): one Gaussian per point of the front cloud, regressed from the voxel features
# ----------------------------------------------------------------------------------------------

# Omega's rotations r_i are quaternions (w, x, y, z) for estimation, turned into rotation matrices
# for operation (the paper, at Eq. 5-6); a rotation matrix acts on column vectors.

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


SCALE_START_LOGIT = -2.0  # sigmoid(-2) = 0.12, Gaussians start small (12 % of the scale range)
OPACITY_START_LOGIT = 2.0  # sigmoid(2) = 0.88, Gaussians start nearly opaque
COLOR_CLAMP = 0.02  # a pixel colour is clamped to [0.02, 0.98] before its logit (0 and 1 have none)


def normalize_points(points: torch.Tensor, bounds) -> torch.Tensor:
    """World points [...,3] -> [-1,1] over the workspace."""
    b = _as_bounds(bounds, points)
    return 2 * (points - b[0]) / (b[1] - b[0]) - 1


def sample_voxel_features(z: torch.Tensor, points: torch.Tensor, bounds) -> torch.Tensor:
    """Trilinear sample of z [B,C,R,R,R] (axes x, y, z) at world points [B,N,3] -> [B,N,C]."""
    grid = normalize_points(points, bounds).flip(-1)  # grid_sample wants (W, H, D) = (z, y, x)
    out = F.grid_sample(z, grid[:, :, None, None, :], align_corners=False)  # [B,C,N,1,1]
    return out[:, :, :, 0, 0].transpose(1, 2)


class GaussianRegressor(nn.Module):
    """Omega = f_reg(z): offset, scale, rotation, colour, opacity and feature h per point."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.max_offset = cfg.max_offset  # a Gaussian stays within max_offset of its point
        self.mlp = nn.Sequential(nn.Linear(cfg.encoder_channels + 6, cfg.hidden_dim), nn.GELU(),
                                 nn.Linear(cfg.hidden_dim, cfg.hidden_dim), nn.GELU(),
                                 nn.Linear(cfg.hidden_dim, 3 + 3 + 4 + 3 + 1 + cfg.feature_dim))

    def forward(self, z: torch.Tensor, points: torch.Tensor, colors: torch.Tensor) -> dict:
        """z [B,C,R,R,R], points [B,N,3], colors [B,N,3] in [0,1] -> Gaussians, each [B,N,...]."""
        cfg = self.cfg
        x = torch.cat([sample_voxel_features(z, points, cfg.bounds),
                       normalize_points(points, cfg.bounds), colors], -1)  # [B,N,C+6]
        out = self.mlp(x)
        offset, scale, rot, color, opacity, h = out.split([3, 3, 4, 3, 1, cfg.feature_dim], -1)
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=out.dtype, device=out.device)
        c = colors.clamp(COLOR_CLAMP, 1 - COLOR_CLAMP)
        return {
            "means": points + self.max_offset * torch.tanh(offset),  # mu_i
            "scales": cfg.min_scale + (cfg.max_scale - cfg.min_scale) * torch.sigmoid(scale + SCALE_START_LOGIT),
            "quats": quat_normalize(identity + rot),  # r_i
            "colors": torch.sigmoid(torch.log(c / (1 - c)) + color),  # c_i, starts at the pixel's
            "opacities": torch.sigmoid(opacity[..., 0] + OPACITY_START_LOGIT),  # alpha_i
            "features": h,  # h_i
        }


# ----------------------------------------------------------------------------------------------
# Renderer: Eq. (2)-(3), alpha blending of projected 3D Gaussians with the rules of 3DGS
# ----------------------------------------------------------------------------------------------
#
# Names as in the paper: alpha_i is Gaussian i's opacity, omega_i = alpha_i exp(-1/2 d^T Sigma'^-1 d)
# its weight at a pixel (d: the pixel centre minus the projected mean; 3DGS calls omega "alpha").
# Eq. (2) as printed multiplies (1 - omega_j) over all N Gaussians; it must run over the Gaussians
# in front of i, sorted by depth, as in 3DGS: C = sum_i c_i omega_i prod_{j<i} (1 - omega_j).
#
# Speed: a Gaussian can only reach pixels where its omega is >= 1/255, i.e. where its Mahalanobis
# distance is <= sqrt(2 ln(255 alpha_i)) <= 3.33. We enumerate exactly those (Gaussian, pixel) pairs
# from each Gaussian's bounding box and sort them once by (pixel, depth): each pixel's list of
# pairs, front to back, is then contiguous. Cost follows the number of overlaps, not N x pixels.
#
# Eq. (2) on those lists, for pixel p with Gaussians i = 0, 1, ... front to back:
#   T_i = prod_{j<i} (1 - omega_j)  each list is one row of a [pixels, longest list + 1] grid that
#                                   starts with a 1; cumprod along the row gives T_i from p's own
#                                   pairs alone (no other pixel's pair enters it: nothing drifts);
#   w_i = omega_i T_i               per pair, set to 0 from the pair that takes T below 1e-4 on;
#   C_p = sum_i c_i w_i             a segmented sum: index_add of every pair into its pixel.

MAX_OMEGA = 0.99  # 3DGS forward.cu: alpha = min(0.99, ...) (3DGS's alpha is the paper's omega, Eq. 2)
MIN_OMEGA = 1.0 / 255.0  # 3DGS: a contribution below 1/255 is skipped
MIN_TRANSMITTANCE = 1e-4  # 3DGS: a pixel stops before transmittance would fall below this
EWA_LOWPASS = 0.3  # 3DGS: low-pass filter added to the 2D covariance, in px^2 (EWA Eq. 31)
NEAR_Z = 0.01  # gsplat's near_plane: camera z <= 0.01 is dropped (the 3DGS rasteriser culls z <= 0.2)
FRUSTUM_CLAMP = 1.3  # 3DGS: x/z, y/z clamped to 1.3 x the half field of view when forming J


def covariance_3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Sigma = R S S^T R^T (3DGS Eq. 6) from [N,4] quaternions and [N,3] standard deviations."""
    RS = quat_to_matrix(quats) * scales[:, None, :]  # [N,3,3]: columns of R scaled by s
    return RS @ RS.transpose(1, 2)


def project_gaussians(means: torch.Tensor, Sigma: torch.Tensor, camera: Camera):
    """World Gaussians -> camera z [N], pixel means [N,2] and 2D covariances [N,2,2] (EWA)."""
    _check_camera(camera)
    _check("Sigma", Sigma, (means.shape[0], 3, 3), finite=False, like=("means", means))  # means: in transform_points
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
    _check("means", means, (None, 3), floating=True)
    N, like = means.shape[0], ("means", means)
    _check("quats", quats, (N, 4), like=like)
    _check("scales", scales, (N, 3), like=like)
    _check("opacities", opacities, (N,), like=like)
    _check("colors", colors, (N, None), like=like)
    if features is not None:
        _check("features", features, (N, None), like=like)
    if N and not bool((scales > 0).all()):
        raise ValueError("scales must be positive (they are standard deviations)")
    if N and not bool(((opacities >= 0) & (opacities <= 1)).all()):
        raise ValueError("opacities must lie in [0, 1]")
    if N and not bool((quats.norm(dim=-1) > 0).all()):
        raise ValueError("quats must be non-zero")


def _overlaps(uv: torch.Tensor, Sigma2d: torch.Tensor, opacities: torch.Tensor, width: int, height: int):
    """(gaussian, pixel) index pairs for every pixel centre inside each Gaussian's exact
    omega >= 1/255 bounding box. Integer work only: nothing here needs a gradient."""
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
        local = torch.arange(gid.shape[0], device=uv.device) - start[gid]  # [P] place in the box
        box_width = size[gid, 0]
        col = lo[:, 0].long()[gid] + local % box_width
        row = lo[:, 1].long()[gid] + local // box_width
        return gid, row * width + col


def in_own_precision(function):
    """Run `function` with autocast off, so a float32 call stays float32 inside a bfloat16 region."""
    @functools.wraps(function)
    def run(*args, **kwargs):
        device = next(a for a in (*args, *kwargs.values()) if torch.is_tensor(a)).device
        with torch.autocast(device.type, enabled=False):
            return function(*args, **kwargs)
    return run


@in_own_precision
def render_gaussians(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor,
                     opacities: torch.Tensor, colors: torch.Tensor, camera: Camera,
                     features: torch.Tensor | None = None) -> dict:
    """Render N Gaussians into `camera` on a black background.

    means [N,3] world, quats [N,4] (w,x,y,z; normalised here), scales [N,3] standard deviations,
    opacities [N] in [0,1], colors [N,C], features [N,F] or None.
    Returns rgb [H,W,C], coverage [H,W] (the sum of the blend weights), depth [H,W] (sum of z_i w_i,
    not divided by coverage) and, with features, features [H,W,F]. Differentiable in every tensor input.
    Names as in the paper: alpha_i is a Gaussian's opacity, omega_i its weight at a pixel. The
    same computation one pixel and one Gaussian at a time, to read first: tests/oracles.render_loop.
    """
    _check_gaussians(means, quats, scales, opacities, colors, features)
    _check_camera(camera)
    H, W = camera.height, camera.width
    C = colors.shape[1]
    dtype, device = means.dtype, means.device

    # Drop Gaussians at camera z <= NEAR_Z; sort the rest once, front to back.
    z_all = transform_points(camera.world_to_camera.to(means), means.detach())[:, 2]
    keep = torch.nonzero(z_all > NEAR_Z).squeeze(1)  # [N']
    keep = keep[torch.argsort(z_all[keep], stable=True)]  # from here on, index = depth rank
    z, uv, Sigma2d = project_gaussians(means[keep], covariance_3d(quats[keep], scales[keep]), camera)
    alpha = opacities[keep].to(dtype)  # [N'] the paper's alpha_i (opacity)
    values = [colors[keep].to(dtype), z[:, None]]  # Eq. (2) blends c_i; Eq. (3) blends h_i with the same weights
    if features is not None:
        values.append(features[keep].to(dtype))
    values = torch.cat(values, 1)  # [N', C+1+F]

    # Exact overlaps, then each pair's weight omega_i (Eq. 2; 3DGS calls it alpha), with 3DGS's cap and skip.
    gid, pix = _overlaps(uv.detach(), Sigma2d.detach(), alpha.detach(), W, H)  # [P], [P]
    conic = torch.linalg.inv(Sigma2d).reshape(-1, 4)[:, [0, 1, 3]]  # [N',3]: Sigma'^-1's a, b, c
    pair = torch.cat([uv, conic, alpha[:, None]], 1).index_select(0, gid)  # [N',6] -> [P,6]
    centre = torch.stack([(pix % W).to(dtype) + 0.5, (pix // W).to(dtype) + 0.5], -1)  # [P,2]
    dx, dy = (centre - pair[:, :2]).unbind(1)  # [P] each
    power = -0.5 * (pair[:, 2] * dx * dx + 2 * pair[:, 3] * dx * dy + pair[:, 4] * dy * dy)
    omega = torch.clamp(pair[:, 5] * torch.exp(power), max=MAX_OMEGA)  # [P] Eq. (2): omega_i = alpha_i exp(...)

    # Drop the skipped pairs (omega < 1/255 changes nothing) and group the rest by pixel; a
    # stable sort keeps each pixel's list in depth order, as _overlaps lists the pairs Gaussian
    # by Gaussian (gid is the depth rank).
    visible = torch.nonzero(omega.detach() >= MIN_OMEGA).squeeze(1)  # [P']
    pix, by_pixel = torch.sort(pix[visible], stable=True)
    order = visible[by_pixel]  # [P']
    gid, omega = gid[order], omega[order]

    # Transmittance per pixel: pixel list k is row k of the grid, its i-th pair sits in slot
    # k x row_length + i + 1 (slot k x row_length holds the 1), padding holds 1 - omega = 1.
    pixels, row, length = torch.unique_consecutive(pix, return_inverse=True, return_counts=True)  # [K],[P'],[K]
    row_length = int(length.max()) + 1 if pix.shape[0] else 1
    first_pair = torch.cumsum(length, 0) - length  # [K] where each pixel's list starts in pix
    slot = torch.arange(pix.shape[0], device=device) - first_pair[row] + row * row_length  # [P']
    one_minus_omega = torch.ones(pixels.shape[0] * row_length, dtype=dtype, device=device)
    one_minus_omega = one_minus_omega.index_copy(0, slot + 1, 1 - omega)  # [K*L]
    T = torch.cumprod(one_minus_omega.reshape(-1, row_length), 1).reshape(-1)  # [K,L] -> [K*L]
    T_before = T.index_select(0, slot)  # [P'] prod_{j<i} (1 - omega_j), over the Gaussians in front
    T_after = T_before * (1 - omega)  # = T at slot + 1, the product the loop computes next
    # A pixel stops before the Gaussian that would bring T below 1e-4: T only falls along a
    # pixel's list, so masking every pair past that point is the same as stopping.
    weight = omega * T_before * (T_after.detach() >= MIN_TRANSMITTANCE)  # Eq. (2): omega_i prod_{j<i} (1 - omega_j)

    out = torch.zeros(H * W, values.shape[1], dtype=dtype, device=device)
    out = out.index_add(0, pix, weight[:, None] * values[gid])  # [H*W, C+1+F], Eq. (2)-(3)
    coverage = torch.zeros(H * W, dtype=dtype, device=device).index_add(0, pix, weight)  # [H*W] sum of weights
    out = out.reshape(H, W, -1)  # [H*W,C+1+F] -> [H,W,C+1+F]
    result = {"rgb": out[..., :C], "depth": out[..., C], "coverage": coverage.reshape(H, W)}
    if features is not None:
        result["features"] = out[..., C + 1:]
    return result


# ----------------------------------------------------------------------------------------------
# psi for Eq. (4): the semantic target features (stand-in for Stable Diffusion, see README)
# ----------------------------------------------------------------------------------------------

class SegmentationFeatures(nn.Module):
    """psi(I_m): a fixed random unit embedding of each pixel's semantic class label.

    The paper uses Stable Diffusion features, which cannot be downloaded here. The simulator's
    semantic segmentation is genuinely semantic, so a fixed embedding of it plays the same role
    for the cosine term of Eq. (4). Any module mapping [H,W] labels (or an image) to [H,W,F]
    features can be passed to ForesightPolicy instead.
    """

    def __init__(self, n_classes: int, dim: int, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("table", F.normalize(torch.randn(n_classes, dim, generator=g), dim=1))

    def forward(self, seg: torch.Tensor) -> torch.Tensor:
        return self.table[seg.long().clamp(0, self.table.shape[0] - 1)]  # [...] -> [...,F]


# ----------------------------------------------------------------------------------------------
# l_cur, Eq. (4): the current scene's Gaussians rendered into the supervision views
# ----------------------------------------------------------------------------------------------

def render_in_views(g: dict, Ks: torch.Tensor, Ts: torch.Tensor, size: int, features: bool) -> list:
    """Render one scene's Gaussians (dict of [N,...]) into V cameras (Ks [V,3,3], Ts [V,4,4])."""
    return [render_gaussians(g["means"], g["quats"], g["scales"], g["opacities"], g["colors"],
                             Camera(K=K, world_to_camera=T, width=size, height=size),
                             features=g["features"] if features else None)
            for K, T in zip(Ks, Ts)]


def supervision_renders(gaussians: dict, batch: dict, cfg: Config, features: bool):
    """(b, v, render) for each scene b of the batch (gaussians: dict of [B,N,...]) in each of its
    supervision views v (batch["sup_K"] [B,V,3,3], batch["sup_T"] [B,V,4,4]), scene by scene."""
    for b in range(batch["sup_K"].shape[0]):
        g = {k: x[b] for k, x in gaussians.items()}
        for v, out in enumerate(render_in_views(g, batch["sup_K"][b], batch["sup_T"][b], cfg.image_size, features)):
            yield b, v, out


def over_background(out: dict, background: float) -> torch.Tensor:
    """The rendered rgb [H,W,C] composited over a uniform background: C + (1 - coverage) bg."""
    return out["rgb"] + (1 - out["coverage"])[..., None] * background


def color_error(out: dict, image: torch.Tensor, background: float, mask: torch.Tensor | None = None) -> torch.Tensor:
    """||I~ - I||^2 per pixel, averaged over the pixels of `mask` [H,W] (all when None), against
    the observed image [H,W,C] in [0,1]."""
    err = ((over_background(out, background) - image) ** 2).sum(-1)  # [H,W]
    if mask is None:
        return err.mean()
    return err[mask].sum() / mask.sum().clamp(min=1)


def current_scene_loss(gaussians: dict, batch: dict, psi: nn.Module, cfg: Config) -> dict:
    """Eq. (4): colour loss + lambda_sem x semantic (1 - cos) loss over the supervision views.

    The Frobenius norm is taken as a mean over pixels rather than a sum, so that the lambdas do
    not depend on the image size, and only over the pixels a Gaussian can explain: those whose
    depth unprojects inside the workspace (batch["sup_mask"]; the paper sums over every pixel,
    but the table beyond the bounds has no Gaussian and only teaches the model to bloat its
    Gaussians). 1 - cos is averaged over the pixels that show an object (label > 0)."""
    color, sem = 0.0, 0.0
    for b, v, out in supervision_renders(gaussians, batch, cfg, features=True):
        color = color + color_error(out, batch["sup_rgb"][b, v], cfg.background, batch["sup_mask"][b, v])
        target = psi(batch["sup_seg"][b, v])  # [H,W,F]
        fg = batch["sup_seg"][b, v] > 0
        cos = F.cosine_similarity(out["features"][fg], target[fg], dim=-1, eps=1e-6)
        sem = sem + (1 - cos).mean() if cos.numel() else sem
    B = batch["sup_rgb"].shape[0]
    color, sem = color / B, sem / B
    return {"cur": color + cfg.lambda_sem * sem, "cur_color": color, "cur_sem": sem}


# ----------------------------------------------------------------------------------------------
# f_predict, Eq. (5)-(6): move each Gaussian as the planned action moves the scene
# ----------------------------------------------------------------------------------------------

HAND_SCALE = 0.05  # m: a Gaussian's position in the gripper's frame is read in units of this
# (about the fingers' reach), squashed by tanh, so that the MLP resolves "between the fingers"
GATE_START_LOGIT = -5.0  # sigmoid(-5) = 0.007, at first nothing follows the gripper


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


class ForesightPredictor(nn.Module):
    """(Delta r_i, Delta mu_i) = f_predict(g_i, a), Eq. (5).

    An MLP per Gaussian reads the Gaussian (position, colour, opacity, feature h), the gripper's
    current pose and the action a, both as numbers and as the Gaussian's position relative to
    them. Objects are rigid (the paper's premise), and what moves during a key-pose step moves
    with the gripper, so the MLP outputs a gate m_i in [0,1] saying how much the Gaussian follows
    the gripper's motion, plus a residual offset and rotation:
        Delta mu_i = m_i (R_a R_0^T (mu_i - p_0) + p_a - mu_i) + delta_i
        Delta r_i  = nlerp(1, q_a q_0^-1; m_i) * (1 + rho_i)
    with m_i = sigmoid(MLP + GATE_START_LOGIT), which has a gradient everywhere, and
    delta_i = residual_bound x tanh(MLP). The MLP also reads the Gaussian's position in the
    gripper's own frame now and at a, in units of HAND_SCALE, so that "between the fingers" is a
    simple function of its inputs.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        n_in = (3 + 3 + 1 + cfg.feature_dim  # the Gaussian: position, colour, opacity, feature h
                + 7 + 1 + 7 + 1  # the gripper's pose and open flag now, and the action a's
                + 3 + 3  # the Gaussian's position relative to the gripper now and to a
                + 3 + 3)  # ... and in the gripper's frame now and at a (tanh of HAND_SCALE units)
        self.mlp = nn.Sequential(nn.Linear(n_in, cfg.hidden_dim), nn.GELU(),
                                 nn.Linear(cfg.hidden_dim, cfg.hidden_dim), nn.GELU(),
                                 nn.Linear(cfg.hidden_dim, 1 + 3 + 4))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, gaussians: dict, gripper_pose: torch.Tensor, gripper_open: torch.Tensor,
                action_position: torch.Tensor, action_quaternion: torch.Tensor,
                action_gripper_open: torch.Tensor) -> dict:
        """gaussians: dict of [B,N,...]; gripper_pose [B,7] (position, quaternion) before the
        action; gripper_open [B]; action position [B,3], quaternion [B,4], gripper_open [B].
        Returns the moved Gaussians, with the gate m_i ("gate", [B,N]), delta_i ("residual",
        [B,N,3], m) and Delta mu_i ("motion", [B,N,3], m) beside them."""
        cfg = self.cfg
        mu = gaussians["means"]  # [B,N,3]
        B, N = mu.shape[:2]
        p0, q0 = gripper_pose[:, :3], quat_normalize(gripper_pose[:, 3:])
        pa, qa = action_position, quat_normalize(action_quaternion)
        span = (cfg.bounds[3] - cfg.bounds[0]) / 2
        per_scene = torch.cat([normalize_points(p0, cfg.bounds), q0, gripper_open[:, None].to(mu),
                               normalize_points(pa, cfg.bounds), qa, action_gripper_open[:, None].to(mu)], 1)
        parts = [normalize_points(mu, cfg.bounds), gaussians["colors"], gaussians["opacities"][..., None],
                 gaussians["features"], per_scene[:, None].expand(B, N, -1),
                 (mu - p0[:, None]) / span, (mu - pa[:, None]) / span,
                 # (R^T v) for every row v is v @ R: [B,N,3] @ [B,3,3]
                 torch.tanh((mu - p0[:, None]) @ quat_to_matrix(q0) / HAND_SCALE),
                 torch.tanh((mu - pa[:, None]) @ quat_to_matrix(qa) / HAND_SCALE)]
        m, delta, rho = self.mlp(torch.cat(parts, -1)).split([1, 3, 4], -1)  # from [B,N,n_in]
        m = torch.sigmoid(m + GATE_START_LOGIT)  # [B,N,1]
        delta = cfg.residual_bound * torch.tanh(delta)  # [B,N,3], m
        q_rel = quat_multiply(qa, quat_conjugate(q0))  # [B,4] the gripper's rotation
        R_rel = quat_to_matrix(q_rel)  # [B,3,3]
        follow = (mu - p0[:, None]) @ R_rel.transpose(1, 2) + pa[:, None]  # [B,N,3]
        delta_mu = m * (follow - mu) + delta
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=mu.dtype, device=mu.device)
        q_follow = torch.where((q_rel[:, :1] < 0), -q_rel, q_rel)[:, None]  # shortest arc, [B,1,4]
        delta_r = quat_multiply(quat_normalize((1 - m) * identity + m * q_follow), quat_normalize(identity + rho))
        moved = dict(gaussians)
        moved["means"] = mu + delta_mu  # Eq. (6): mu+ = mu + Delta mu
        # Eq. (6) writes r+ = r + Delta r; rotations compose by the quaternion product, so here
        # r+ = Delta r * r, which rotates Sigma by Delta r (colour, opacity, h unchanged)
        moved["quats"] = quat_multiply(delta_r, gaussians["quats"])
        moved["gate"] = m[..., 0]
        moved["residual"] = delta
        moved["motion"] = delta_mu
        return moved


# ----------------------------------------------------------------------------------------------
# Chamfer distance: Eq. (8)
# ----------------------------------------------------------------------------------------------

@in_own_precision
def chamfer_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. (8): mean_x min_y |x-y|^2 + mean_y min_x |x-y|^2 for clouds x [N,3], y [M,3].

    Exact and differentiable (the gradient flows through the nearest pair, as for min); memory is
    O(chunk + N + M) rather than O(N M). nearest_neighbours, the exact search, is plumbing at the file's end.
    """
    _check("x", x, (None, 3), floating=True)
    _check("y", y, (None, 3), like=("x", x))
    if x.shape[0] == 0 or y.shape[0] == 0:
        raise ValueError(f"chamfer_distance needs non-empty clouds, got x {list(x.shape)} and y {list(y.shape)}")
    x_to_y = ((x - y[nearest_neighbours(x, y)]) ** 2).sum(1).mean()
    y_to_x = ((y - x[nearest_neighbours(y, x)]) ** 2).sum(1).mean()
    return x_to_y + y_to_x


# ----------------------------------------------------------------------------------------------
# The default d, not in the paper: the outlier share where the front camera sees both frames, per task object
# ----------------------------------------------------------------------------------------------

OUTLIER_RADIUS = 0.015  # m: a point with no neighbour within 1.5 cm (~a front-camera pixel at the table) is "off"
ROBOT_DILATION_PX = 2  # the arm's pixel mask grows by this much (~2.4 cm at the table) before it hides anything
OBJECT_MIN_POINTS = 20  # an object with fewer points than this in both clouds is too small to judge


def pixel_of(points: torch.Tensor, camera: Camera) -> torch.Tensor:
    """World points [N,3] -> [N] row-major pixel index in `camera`, -1 behind the near plane or off the image."""
    _check_camera(camera)
    _check("points", points, (None, 3), floating=True)
    cam, K = transform_points(camera.world_to_camera.to(points), points), camera.K.to(points)  # [N,3], [3,3]
    z = cam[:, 2]
    uv = cam[:, :2] / z.clamp_min(NEAR_Z)[:, None] @ K[:2, :2].T + K[:2, 2]  # [N,2]
    c, r = uv[:, 0].floor().long(), uv[:, 1].floor().long()
    inside = (z > NEAR_Z) & (c >= 0) & (c < camera.width) & (r >= 0) & (r < camera.height)
    return torch.where(inside, r * camera.width + c, torch.full_like(c, -1))


def visible_points(points: torch.Tensor, camera: Camera, hidden: torch.Tensor,
                   dilation: int = ROBOT_DILATION_PX) -> torch.Tensor:
    """[N] bool: the points that project onto a pixel not covered by `hidden` [H,W] bool grown by `dilation` px."""
    _check_camera(camera)
    _check_mask("hidden", hidden, camera)
    if dilation > 0:
        grown = F.max_pool2d(hidden[None, None].float(), 2 * dilation + 1, stride=1, padding=dilation)
        hidden = grown[0, 0] > 0.5
    pixels = pixel_of(points, camera)
    keep = pixels >= 0
    keep[keep.clone()] = ~hidden.reshape(-1)[pixels[keep]]
    return keep


def outlier_share(x: torch.Tensor, y: torch.Tensor, radius: float = OUTLIER_RADIUS) -> torch.Tensor:
    """The share of points whose nearest neighbour in the other cloud is farther than `radius`, averaged
    over x -> y and y -> x; in [0, 1]. A robust stand-in for Chamfer's mean of squares: a few far points
    weigh no more than their share. 0 when both clouds are empty, 1 when exactly one is."""
    _check("x", x, (None, 3), floating=True)
    _check("y", y, (None, 3), like=("x", x))
    if x.shape[0] == 0 or y.shape[0] == 0:
        return torch.tensor(float(x.shape[0] != y.shape[0]), dtype=x.dtype, device=x.device)
    x_far = ((x - y[nearest_neighbours(x, y)]) ** 2).sum(1) > radius ** 2  # [N]
    y_far = ((y - x[nearest_neighbours(y, x)]) ** 2).sum(1) > radius ** 2  # [M]
    return 0.5 * (x_far.to(x.dtype).mean() + y_far.to(x.dtype).mean())  # in the clouds' dtype


def visible_outlier_distance(P_tilde: torch.Tensor, P_plus: torch.Tensor, camera: Camera,
                             robot_before: torch.Tensor, robot_after: torch.Tensor) -> torch.Tensor:
    """Not Eq. (8): the outlier share of the foresight P_tilde [N,3] and the observation P_plus [M,3] where the
    front camera sees both frames: both lose the points on the pixels the arm covers before or after the action
    (robot_before / robot_after [H,W] bool, dilated), so what one side loses is no outlier of the other; the arm
    hiding and revealing the table dominates Eq. (8)'s d on correct steps (studies/detection_breakdown.py)."""
    _check_camera(camera)
    _check_mask("robot_before", robot_before, camera)
    _check_mask("robot_after", robot_after, camera)
    hidden = robot_before | robot_after  # [H,W]
    return outlier_share(P_tilde[visible_points(P_tilde, camera, hidden)],
                         P_plus[visible_points(P_plus, camera, hidden)])


def object_outlier_distance(P_tilde: torch.Tensor, tilde_labels: torch.Tensor, P_plus: torch.Tensor,
                            plus_labels: torch.Tensor, camera: Camera, robot_before: torch.Tensor, robot_after: torch.Tensor,
                            not_objects: tuple, min_points: int = OBJECT_MIN_POINTS) -> torch.Tensor:
    """Not Eq. (8): visible_outlier_distance of each task object on its own, the largest. The
    objects are the semantic labels (of the Gaussians, tilde_labels [N], and of the observed
    points, plus_labels [M]) but not_objects (background, table, robot); one with fewer than
    min_points on both sides is skipped, and with none left d is 0. A small object nudged 3 cm is
    a few per cent of the scene's points but most of its own, so its own share sees it."""
    _check("tilde_labels", tilde_labels, (P_tilde.shape[0],))
    _check("plus_labels", plus_labels, (P_plus.shape[0],))
    worst = P_tilde.new_zeros(())
    for c in sorted((set(tilde_labels.tolist()) | set(plus_labels.tolist())) - set(not_objects)):
        a, b = P_tilde[tilde_labels == c], P_plus[plus_labels == c]
        if max(a.shape[0], b.shape[0]) >= min_points:
            worst = torch.maximum(worst, visible_outlier_distance(a, b, camera, robot_before, robot_after))
    return worst


# ----------------------------------------------------------------------------------------------
# l_pre, Eq. (7): the foresight rendered into the post-action views, and Eq. (8)'s D to the next cloud
# ----------------------------------------------------------------------------------------------

def future_scene_loss(predicted: dict, batch: dict, cfg: Config) -> dict:
    """Eq. (7): colour loss of the foresight in the post-action views (over the pixels inside the
    workspace, as in Eq. 4) + lambda_p x Chamfer between the predicted means and the ground-truth
    next cloud."""
    color, chamfer = 0.0, 0.0
    for b, v, out in supervision_renders(predicted, batch, cfg, features=False):
        color = color + color_error(out, batch["next_sup_rgb"][b, v], cfg.background, batch["next_sup_mask"][b, v])
    B = batch["next_sup_rgb"].shape[0]
    for b in range(B):
        chamfer = chamfer + chamfer_distance(predicted["means"][b], batch["next_points"][b])
    color, chamfer = color / B, chamfer / B
    return {"pre": color + cfg.lambda_p * chamfer, "pre_color": color, "pre_chamfer": chamfer}


# ----------------------------------------------------------------------------------------------
# Language: a word vocabulary from the task templates (stand-in for CLIP, see README)
# ----------------------------------------------------------------------------------------------

PAD, UNKNOWN = 0, 1


def words_of(text: str) -> list[str]:
    """Lower-case words with punctuation stripped."""
    cleaned = "".join(ch if ch.isalnum() else " " for ch in text.lower())
    return cleaned.split()


class Vocabulary:
    def __init__(self, words):
        self.words = sorted(set(w for text in words for w in words_of(text)))
        self.index = {w: i + 2 for i, w in enumerate(self.words)}  # 0 = padding, 1 = unknown

    def __len__(self) -> int:
        return len(self.words) + 2

    def encode(self, text: str, max_tokens: int) -> torch.Tensor:
        """Instruction -> [max_tokens] long ids, padded with 0, cut at max_tokens."""
        ids = [self.index.get(w, UNKNOWN) for w in words_of(text)][:max_tokens]
        return torch.tensor(ids + [PAD] * (max_tokens - len(ids)), dtype=torch.long)


# ----------------------------------------------------------------------------------------------
# o for Eq. (9): PerAct's voxel grid of the front cloud (10 channels)
# ----------------------------------------------------------------------------------------------

VOXEL_CHANNELS = 10  # mean xyz (3), mean rgb (3), normalised voxel index (3), occupancy (1)


def point_to_voxel(points: torch.Tensor, bounds, resolution: int) -> torch.Tensor:
    """[...,3] world points -> [...,3] long voxel indices (clamped into the grid)."""
    _check("points", points, (..., 3), floating=True)
    R = _check_resolution(resolution)
    b = _as_bounds(bounds, points)
    idx = torch.floor((points - b[0]) / (b[1] - b[0]) * R).long()
    return idx.clamp(0, R - 1)


def voxel_to_point(index: torch.Tensor, bounds, resolution: int, dtype=torch.float32) -> torch.Tensor:
    """[...,3] voxel indices -> [...,3] world points at the voxel centres."""
    _check("index", index, (..., 3))
    if index.is_floating_point() or index.dtype == torch.bool:
        raise ValueError(f"index must hold integer voxel indices (e.g. from point_to_voxel), got {index.dtype}")
    R = _check_resolution(resolution)
    b = _as_bounds(bounds, torch.empty(0, dtype=dtype, device=index.device))
    return b[0] + (index.to(dtype) + 0.5) * (b[1] - b[0]) / R


def flat_voxel_index(ijk: torch.Tensor, R: int) -> torch.Tensor:
    """Voxel indices [...,3] (x, y, z) -> flat indices [...] in the order of an [R,R,R] grid."""
    return (ijk[..., 0] * R + ijk[..., 1]) * R + ijk[..., 2]


def voxel_index_of(flat: torch.Tensor, R: int) -> torch.Tensor:
    """Flat indices [...] -> voxel indices [...,3]; the inverse of flat_voxel_index."""
    return torch.stack([flat // (R * R), (flat // R) % R, flat % R], -1)


def voxelize(points: torch.Tensor, colors: torch.Tensor, bounds, resolution: int) -> torch.Tensor:
    """Points [P,3] with colours [P,3] -> PerAct's voxel grid [10,R,R,R] (axes x, y, z).

    Channels: mean xyz of the points in each voxel, their mean rgb, the voxel's index divided by
    R-1 (on every voxel, occupied or not), occupancy. Points outside `bounds` are ignored.
    """
    _check("points", points, (None, 3), floating=True)
    _check("colors", colors, (points.shape[0], 3), like=("points", points))
    R = _check_resolution(resolution)
    keep = in_bounds(points, bounds)
    p, c = points[keep], colors[keep]
    ijk = point_to_voxel(p, bounds, R)  # [P',3]
    flat = flat_voxel_index(ijk, R)  # [P']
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
# f_sem, Eq. (9): a multi-scale voxel encoder (a shallow 3D U-Net)
# ----------------------------------------------------------------------------------------------

class Conv3d(nn.Conv3d):
    """nn.Conv3d through oneDNN on a CPU at every batch size. For one example this small,
    PyTorch's kernel choice falls to its im2col convolution, 4-8x slower here than the oneDNN
    kernel that the training batches get (and a few ulp away from it)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 1 and x.device.type == "cpu" and x.dtype == torch.float32 and torch.backends.mkldnn.is_available():
            return torch.ops.aten.mkldnn_convolution(x, self.weight, self.bias, self.padding, self.stride,
                                                     self.dilation, self.groups)
        return super().forward(x)


def observation_channels(cfg: Config) -> int:
    """The channels of o: PerAct's ten, and with cfg.color_prior the colour matches (color_match)."""
    return VOXEL_CHANNELS + (COLOR_MATCH_WORDS if cfg.color_prior else 0)


class VoxelEncoder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        C = cfg.encoder_channels
        # the full-resolution layers set the cost on a CPU, so the fine scale is kept narrow
        self.stem = nn.Sequential(Conv3d(observation_channels(cfg), C // 2, 3, padding=1), nn.GELU())
        self.down = nn.Sequential(Conv3d(C // 2, C, 3, stride=2, padding=1), nn.GELU(),
                                  Conv3d(C, C, 3, padding=1), nn.GELU())
        self.fuse = nn.Sequential(nn.Conv3d(C // 2 + C, C, 1), nn.GELU())

    def forward(self, voxels: torch.Tensor) -> torch.Tensor:
        fine = self.stem(voxels)  # [B,10,R,R,R] -> [B,C/2,R,R,R]
        coarse = self.down(fine)  # -> [B,C,R/2,R/2,R/2]
        # fuse(cat(fine, nearest_up(coarse))) with the 1x1 conv split in its two halves: a 1x1
        # conv commutes with nearest upsampling, so the coarse half runs at R/2 and is upsampled
        # after it (each coarse voxel's result added to its 2^3 fine voxels)
        conv = self.fuse[0]
        from_fine = F.conv3d(fine, conv.weight[:, : fine.shape[1]], conv.bias)  # [B,C,R,R,R]
        from_coarse = F.conv3d(coarse, conv.weight[:, fine.shape[1]:])  # [B,C,R/2,R/2,R/2]
        out = from_fine + F.interpolate(from_coarse, size=from_fine.shape[2:], mode="nearest")
        return self.fuse[1](out)  # [B,C,R,R,R]


# ----------------------------------------------------------------------------------------------
# f_action, Eq. (10): a PerceiverIO-like transformer with PerAct's heads
# ----------------------------------------------------------------------------------------------

INIT_STD = 0.02  # learned positions and latents start as N(0, 0.02^2), as in ViT and Perceiver IO
MLP_RATIO = 2  # an attention block's MLP is this many times wider than its tokens (a CPU-sized choice)


class AttentionBlock(nn.Module):
    """Pre-norm attention of queries over a context (self-attention when context is queries),
    then an MLP; both residual."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm_q, self.norm_kv, self.norm_mlp = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, MLP_RATIO * dim), nn.GELU(), nn.Linear(MLP_RATIO * dim, dim))

    def forward(self, q: torch.Tensor, context: torch.Tensor | None = None,
                padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        kv = self.norm_q(q) if context is None else self.norm_kv(context)
        q = q + self.attn(self.norm_q(q), kv, kv, key_padding_mask=padding_mask, need_weights=False)[0]
        return q + self.mlp(self.norm_mlp(q))


# The stand-in for what CLIP knows of colour words, declared as psi stands in for Stable Diffusion:
# a colour word's embedding carries its palette value in COLOR_DIMS fixed dimensions, so f_action
# can learn one comparison between a word's colour and a voxel's instead of one link per word.
PALETTE = {  # RLBench's 20 colour names and values (rlbench/const.py); tasks.py paints with them
    "red": (1.0, 0.0, 0.0), "maroon": (0.5, 0.0, 0.0), "lime": (0.0, 1.0, 0.0),
    "green": (0.0, 0.5, 0.0), "blue": (0.0, 0.0, 1.0), "navy": (0.0, 0.0, 0.5),
    "yellow": (1.0, 1.0, 0.0), "cyan": (0.0, 1.0, 1.0), "magenta": (1.0, 0.0, 1.0),
    "silver": (0.75, 0.75, 0.75), "gray": (0.5, 0.5, 0.5), "orange": (1.0, 0.5, 0.0),
    "olive": (0.5, 0.5, 0.0), "purple": (0.5, 0.0, 0.5), "teal": (0.0, 0.5, 0.5),
    "azure": (0.0, 0.5, 1.0), "violet": (0.5, 0.0, 1.0), "rose": (1.0, 0.0, 0.5),
    "black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0),
}
COLOR_DIMS = 4  # the palette's r, g, b and a 1 that says "a colour word"; zeros for every other word
# With the same knowledge f_sem sees where the named colours are: per colour word, how near each
# voxel's colour is to the word's paint under some shade of light.
COLOR_MATCH_WORDS = 3  # the instruction's first three colour words (push buttons names three)
SHADE = (0.55, 0.95)  # a lit face shows its paint times this (the front camera, measured)
COLOR_MATCH_SIGMA = 0.1  # rgb distance at which the match falls to exp(-1/2)


def word_colors(vocab: Vocabulary) -> torch.Tensor:
    """[len(vocab), COLOR_DIMS]: each token's (palette rgb, 1) if it is a colour word, else zeros."""
    known = torch.zeros(len(vocab), COLOR_DIMS)
    for word, i in vocab.index.items():
        if word in PALETTE:
            known[i] = torch.tensor([*PALETTE[word], 1.0])
    return known


def color_match(voxels: torch.Tensor, word_colors: torch.Tensor) -> torch.Tensor:
    """voxels [B,10,R,R,R], the instruction's words as word_colors rows [B,L,4] ->
    [B,COLOR_MATCH_WORDS,R,R,R]: occupancy x exp(-|rgb - s c|^2 / (2 sigma^2)) for the paint c of
    each of the first colour words, s the best shade in SHADE; zeros where there are fewer words.
    With cfg.color_prior these channels follow PerAct's ten in o, the input of f_sem."""
    first = torch.argsort((word_colors[..., 3] == 0).to(torch.int8), dim=1, stable=True)[:, :COLOR_MATCH_WORDS]
    words = torch.gather(word_colors, 1, first[..., None].expand(-1, -1, COLOR_DIMS))  # [B,K,4]
    paint, present = words[..., :3], words[..., 3]  # [B,K,3], [B,K]
    rgb, occupied = voxels[:, 3:6], voxels[:, 9]  # [B,3,R,R,R], [B,R,R,R]
    grid = (...,) + (None,) * 3
    shade = torch.einsum("bkc,bcxyz->bkxyz", paint, rgb) / (paint ** 2).sum(-1).clamp_min(1e-6)[grid]
    shade = shade.clamp(*SHADE)  # [B,K,R,R,R]; any shade for black, whose paint is 0
    d2 = ((rgb[:, None] - shade[:, :, None] * paint[..., None, None, None]) ** 2).sum(2)  # [B,K,R,R,R]
    return occupied[:, None] * present[grid] * torch.exp(-d2 / (2 * COLOR_MATCH_SIGMA ** 2))


class LanguageEncoder(nn.Module):
    """Word embeddings + positions + one self-attention layer: the stand-in for CLIP's text tower.
    With cfg.color_prior the first COLOR_DIMS dimensions of each word are fixed (PALETTE)."""

    def __init__(self, vocab: Vocabulary, cfg: Config):
        super().__init__()
        self.embed = nn.Embedding(len(vocab), cfg.latent_dim, padding_idx=PAD)
        self.position = nn.Parameter(torch.randn(cfg.max_tokens, cfg.latent_dim) * INIT_STD)
        self.block = AttentionBlock(cfg.latent_dim, cfg.n_heads)
        self.color_prior = cfg.color_prior
        self.register_buffer("word_colors", word_colors(vocab), persistent=False)  # derived from the vocabulary

    def forward(self, tokens: torch.Tensor):
        pad = tokens == PAD  # [B,L]
        pad = pad & ~pad.all(1, keepdim=True)  # an empty instruction still attends to its pads
        x = self.embed(tokens)  # [B,L] -> [B,L,D]
        if self.color_prior:
            x = torch.cat([self.word_colors[tokens], x[..., COLOR_DIMS:]], -1)
        x = x + self.position[: tokens.shape[1]]
        return self.block(x, padding_mask=pad), pad


class ActionTransformer(nn.Module):
    """PerceiverIO: voxel patches, words and proprioception are cross-attended into a small set of
    latents, which self-attend and are decoded back onto the voxel patches. The pooled words and
    the proprioception (which holds the key-pose counter) are also added to every patch token, so
    each voxel knows the task and the stage (PerAct: context tokens only).
    PerAct's heads: the translation heatmap over every voxel (each decoded patch token unfolds
    into its p^3 voxels, plus a per-voxel term from f_sem), and rotation / gripper / collision
    from the features at the chosen voxel and a global max-pool."""

    def __init__(self, vocab: Vocabulary, cfg: Config):
        super().__init__()
        C, D, R, p = cfg.encoder_channels, cfg.latent_dim, cfg.voxel_resolution, cfg.patch_size
        if R % p:
            raise ValueError(f"voxel_resolution {R} must be a multiple of patch_size {p}")
        self.cfg = cfg
        n_patches = (R // p) ** 3
        self.patchify = nn.Conv3d(C, D, p, stride=p)
        self.patch_position = nn.Parameter(torch.randn(n_patches, D) * INIT_STD)
        self.language = LanguageEncoder(vocab, cfg)
        self.proprio = nn.Linear(cfg.proprio_dim, D)
        # [pooled words, proprio] -> a vector added to every patch token
        self.condition = nn.Sequential(nn.Linear(2 * D, D), nn.GELU(), nn.Linear(D, D))
        self.latents = nn.Parameter(torch.randn(cfg.n_latents, D) * INIT_STD)
        self.encode = AttentionBlock(D, cfg.n_heads)
        self.process = nn.ModuleList(AttentionBlock(D, cfg.n_heads) for _ in range(cfg.n_layers))
        self.decode = AttentionBlock(D, cfg.n_heads)
        self.unpatchify = nn.Linear(D, p ** 3)  # a patch token -> logits of its p^3 voxels
        # PerAct's decoder: each voxel reads its f_sem feature together with its patch's decoded
        # token (upsampled), through a 1x1x1 conv MLP. The first conv of cat(z, up(token)) is
        # split into its two linear halves, so the token half runs once per patch.
        self.voxel_from_z = nn.Conv3d(C, C, 1)  # [B,C,R,R,R] -> [B,C,R,R,R]
        self.voxel_from_token = nn.Linear(D, C)  # [B,g^3,D] -> [B,g^3,C]
        self.voxel_logit = nn.Sequential(nn.GELU(), nn.Conv3d(C, 1, 1))  # -> [B,1,R,R,R]
        self.heads = nn.Sequential(nn.Linear(2 * (C + D), 2 * D), nn.GELU(),
                                   nn.Linear(2 * D, 3 * cfg.rotation_bins + 2 + 2))

    def forward(self, z: torch.Tensor, tokens: torch.Tensor, proprio: torch.Tensor,
                trans_index: torch.Tensor | None = None) -> dict:
        """z [B,C,R,R,R], tokens [B,L], proprio [B,4]; trans_index [B,3] picks the voxel whose
        features feed the rotation/gripper/collision heads (teacher forcing in training; the
        heatmap's argmax when None)."""
        B, C, R = z.shape[0], z.shape[1], z.shape[2]
        p = self.cfg.patch_size
        g = R // p
        patches = self.patchify(z).flatten(2).transpose(1, 2) + self.patch_position  # [B,g^3,D]
        words, pad = self.language(tokens)  # [B,L,D], [B,L]
        prop = self.proprio(proprio)[:, None]  # [B,1,D]
        keep = (~pad).to(words.dtype)[..., None]  # [B,L,1]
        pooled = (words * keep).sum(1) / keep.sum(1).clamp(min=1.0)  # [B,D]
        patches = patches + self.condition(torch.cat([pooled, prop[:, 0]], 1))[:, None]  # [B,g^3,D]
        inputs = torch.cat([patches, words, prop], 1)  # [B,g^3+L+1,D]
        mask = torch.cat([torch.zeros(B, patches.shape[1], dtype=torch.bool, device=z.device), pad,
                          torch.zeros(B, 1, dtype=torch.bool, device=z.device)], 1)
        latents = self.encode(self.latents.expand(B, -1, -1), inputs, mask)  # [B,n_latents,D]
        for block in self.process:
            latents = block(latents)
        decoded = self.decode(patches, latents)  # [B,g^3,D]
        local_logits = self.unpatchify(decoded).reshape(B, g, g, g, p, p, p)  # [B,g,g,g,p,p,p]
        # [B,a,b,c,u,v,w] -> [B,a,u,b,v,c,w] -> [B,R,R,R]: voxel (i,j,k) = (a p + u, b p + v, c p + w)
        local_logits = local_logits.permute(0, 1, 4, 2, 5, 3, 6).reshape(B, R, R, R)
        token = self.voxel_from_token(decoded).transpose(1, 2).reshape(B, C, g, 1, g, 1, g, 1)  # [B,C,g,1,g,1,g,1]
        # [B,C,R,R,R] -> [B,C,g,p,g,p,g,p] (voxel (a p + u, ...) at [a,u,...]): each patch's token to its p^3 voxels
        per_voxel = self.voxel_from_z(z).view(B, C, g, p, g, p, g, p) + token
        voxel = self.voxel_logit(per_voxel.view(B, C, R, R, R))[:, 0]  # [B,R,R,R]
        heatmap = (local_logits + voxel).flatten(1)  # [B,R^3]
        if trans_index is None:
            flat = heatmap.argmax(1)
            trans_index = voxel_index_of(flat, R)
        i, j, k = trans_index.unbind(-1)  # [B] each
        batch = torch.arange(B, device=z.device)
        patch = ((i // p) * g + j // p) * g + k // p
        local = torch.cat([z[batch, :, i, j, k], decoded[batch, patch]], 1)  # [B,C+D]
        pooled = torch.cat([z.flatten(2).amax(2), decoded.amax(1)], 1)  # [B,C+D]
        out = self.heads(torch.cat([local, pooled], 1))  # [B,3*72+4]
        nb = self.cfg.rotation_bins
        return {"translation": heatmap, "rotation": out[:, : 3 * nb].reshape(B, 3, nb),
                "gripper": out[:, 3 * nb: 3 * nb + 2], "collision": out[:, 3 * nb + 2:]}


# ----------------------------------------------------------------------------------------------
# f_action's rotation: PerAct's bins per Euler angle (extrinsic xyz, in degrees)
# ----------------------------------------------------------------------------------------------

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


def discretize_rotation(q: torch.Tensor, n_bins: int) -> torch.Tensor:
    """[...,4] quaternions -> [...,3] long bin indices in [0, n_bins) per Euler axis (PerAct: 72
    bins of 5 degrees); bin b is centred at b x 360 / n_bins - 180 degrees."""
    euler = quat_to_euler(q) + 180.0  # [0, 360]
    bins = torch.round(euler / (360.0 / n_bins)).long()
    return bins % n_bins  # 360 degrees is bin 0 again


def undiscretize_rotation(bins: torch.Tensor, n_bins: int, dtype=torch.float32) -> torch.Tensor:
    """[...,3] bin indices -> [...,4] quaternions at the bin centres."""
    return euler_to_quat(bins.to(dtype) * (360.0 / n_bins) - 180.0)


# ----------------------------------------------------------------------------------------------
# l_action: PerAct's four cross-entropies on f_action's heads (Eq. 10)
# ----------------------------------------------------------------------------------------------

def soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of -sum_c p_c log softmax(logits)_c, logits and target [B,C]."""
    return -(target.to(logits.dtype) * F.log_softmax(logits, -1)).sum(-1).mean()


def translation_target(index: torch.Tensor, R: int, sigma: float) -> torch.Tensor:
    """[B,3] voxel indices -> [B,R^3] target: a 3D Gaussian of `sigma` voxels around the index,
    normalised (RVT's smoothed heatmap); one-hot when sigma is 0 (PerAct)."""
    if sigma <= 0:
        return F.one_hot(flat_voxel_index(index, R), R ** 3).float()
    grid = torch.arange(R, device=index.device, dtype=torch.float32)
    sq = [(grid[None] - index[:, a, None]) ** 2 / (2 * sigma ** 2) for a in range(3)]  # [B,R] per axis
    logp = sq[0][:, :, None, None] + sq[1][:, None, :, None] + sq[2][:, None, None, :]  # [B,R,R,R]
    return F.softmax(-logp.flatten(1), -1)  # [B,R^3]


def bin_distance(a: torch.Tensor, b: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Circular distance between rotation bin indices (bin n_bins - 1 is next to bin 0)."""
    d = (a - b).remainder(n_bins)
    return torch.minimum(d, n_bins - d)


def rotation_target(bins: torch.Tensor, n_bins: int, sigma: float) -> torch.Tensor:
    """[B,3] bin indices -> [B,3,n_bins]: a circular Gaussian of `sigma` bins (one-hot at 0)."""
    d = bin_distance(torch.arange(n_bins, device=bins.device), bins[..., None], n_bins).float()  # [B,3,n_bins]
    if sigma <= 0:
        return (d == 0).float()
    return F.softmax(-d ** 2 / (2 * sigma ** 2), -1)


def action_loss(logits: dict, batch: dict, cfg: Config) -> dict:
    """l_action: PerAct's four cross-entropies, with Gaussian-smoothed translation and rotation
    targets (cfg.trans_sigma, cfg.rot_sigma; 0 gives PerAct's one-hot targets)."""
    R = round(logits["translation"].shape[1] ** (1 / 3))
    rot = logits["rotation"]  # [B,3,nb]
    terms = {
        "trans": soft_cross_entropy(logits["translation"], translation_target(batch["trans_index"], R, cfg.trans_sigma)),
        "rot": soft_cross_entropy(rot.flatten(0, 1),
                                  rotation_target(batch["rot_bins"], rot.shape[-1], cfg.rot_sigma).flatten(0, 1))
        * 3,  # the mean over B x 3 Euler axes, times 3: summed over the axes as PerAct does
        "grip": F.cross_entropy(logits["gripper"], batch["grip"]),
        "coll": F.cross_entropy(logits["collision"], batch["coll"]),
    }
    terms["action"] = terms["trans"] + terms["rot"] + terms["grip"] + terms["coll"]
    return terms


# ----------------------------------------------------------------------------------------------
# l_total, Eq. (11)
# ----------------------------------------------------------------------------------------------

def total_loss(l_action: torch.Tensor, l_cur: torch.Tensor, l_pre: torch.Tensor, cfg: Config) -> torch.Tensor:
    return l_action + cfg.lambda_cur * l_cur + cfg.lambda_pre * l_pre  # Eq. (11)


# ----------------------------------------------------------------------------------------------
# The policy: f_sem -> f_action acts; f_reg -> f_predict foresees
# ----------------------------------------------------------------------------------------------

def gripper_was_open(batch: dict) -> torch.Tensor:
    """[B] 1 where the gripper was open before the action, 0 where closed: proprio's first entry."""
    return batch["proprio"][:, 0]


def expert_action(batch: dict, dtype: torch.dtype = torch.float32) -> dict:
    """The demo's key pose of each example of a training batch as an action batch (f_predict's a)."""
    return {"position": batch["action_position"], "quaternion": batch["action_quaternion"],
            "gripper_open": batch["grip"].to(dtype)}


class ForesightPolicy(nn.Module):
    def __init__(self, cfg: Config, vocab: Vocabulary, psi: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self.vocab = vocab
        self.f_sem = VoxelEncoder(cfg)
        self.f_action = ActionTransformer(vocab, cfg)
        self.f_reg = GaussianRegressor(cfg)
        self.f_predict = ForesightPredictor(cfg)
        self.psi = psi if psi is not None else SegmentationFeatures(cfg.n_semantic_classes, cfg.feature_dim)

    def zero_initialised(self) -> list:
        """Parameters that start at zero (f_predict's last layer: the foresight starts as 'nothing
        moves'); an optimiser must not scale their steps by their norm."""
        return [self.f_predict.mlp[-1].weight, self.f_predict.mlp[-1].bias]

    def forward(self, batch: dict, teacher: bool = True):
        """-> z [B,C,R,R,R] (Eq. 9) and the action logits (Eq. 10)."""
        z = self.f_sem(batch["voxels"])
        logits = self.f_action(z, batch["tokens"], batch["proprio"],
                               batch["trans_index"] if teacher else None)
        return z, logits

    def foresee(self, z: torch.Tensor, batch: dict, action: dict) -> tuple[dict, dict]:
        """Omega = f_reg(z) (Eq. 1) and Omega+ = f_predict(Omega, a) (Eq. 5-6)."""
        current = self.f_reg(z, batch["points"], batch["point_colors"])
        future = self.f_predict(current, batch["gripper_pose"], gripper_was_open(batch),
                                action["position"], action["quaternion"], action["gripper_open"])
        return current, future

    def losses(self, batch: dict, phase: int) -> dict:
        """Phase 1: l_action only. Phase 2: Eq. (11) with the expert's action driving f_predict;
        with lambda_cur = lambda_pre = 0 it is l_action alone (the PerAct-style baseline), and the
        Gaussians are not rendered at all."""
        with torch.autocast(batch["voxels"].device.type, dtype=torch.bfloat16, enabled=self.cfg.bfloat16):
            z, logits = self(batch)
        z, logits = z.float(), {k: v.float() for k, v in logits.items()}  # everything after f_action in float32
        terms = action_loss(logits, batch, self.cfg)
        if phase == 1 or (self.cfg.lambda_cur == 0 and self.cfg.lambda_pre == 0):  # or PerAct-style
            terms["total"] = terms["action"]
            return terms
        current, future = self.foresee(z, batch, expert_action(batch, z.dtype))
        terms.update(current_scene_loss(current, batch, self.psi, self.cfg))
        terms.update(future_scene_loss(future, batch, self.cfg))
        terms["total"] = total_loss(terms["action"], terms["cur"], terms["pre"], self.cfg)
        return terms

    def decode(self, logits: dict) -> dict:
        """Logits -> a key pose: the heatmap's voxel centre, the rotation bins' centres, flags."""
        R = self.cfg.voxel_resolution
        flat = logits["translation"].argmax(1)
        index = voxel_index_of(flat, R)  # [B,3]
        bins = logits["rotation"].argmax(-1)  # [B,3]
        return {"trans_index": index, "rot_bins": bins,
                "position": voxel_to_point(index, self.cfg.bounds, R, dtype=logits["translation"].dtype),
                "quaternion": undiscretize_rotation(bins, self.cfg.rotation_bins, dtype=logits["translation"].dtype),
                "gripper_open": logits["gripper"].argmax(1).to(logits["translation"].dtype),
                "avoid_collisions": logits["collision"].argmax(1).bool()}

    @torch.no_grad()
    def act(self, batch: dict) -> tuple[dict, torch.Tensor]:
        """Algorithm 1 lines 3-4: z = f_sem(o), a = f_action(z, q, p). Returns a and z."""
        z, logits = self(batch, teacher=False)
        return self.decode(logits), z

    @torch.no_grad()
    def key_pose_hits(self, batch: dict) -> tuple[dict, dict]:
        """The teacher-forced key poses of `batch` against their labels: [B] bools per metric
        (translation voxel exact / within one on every axis, Euler bins exact / within one, the
        gripper and collision flags), and the decoded key poses."""
        z, logits = self(batch, teacher=True)
        a = self.decode(logits)
        bin_error = bin_distance(a["rot_bins"], batch["rot_bins"], self.cfg.rotation_bins)  # [B,3]
        return {"trans": (a["trans_index"] == batch["trans_index"]).all(1),
                "trans_1": ((a["trans_index"] - batch["trans_index"]).abs() <= 1).all(1),
                "rot": (a["rot_bins"] == batch["rot_bins"]).all(1),
                "rot_1": (bin_error <= 1).all(1),
                "grip": a["gripper_open"].long() == batch["grip"],
                "coll": a["avoid_collisions"].long() == batch["coll"]}, a

    def action_accuracy(self, batch: dict) -> dict:
        """The share of key_pose_hits per metric."""
        return {k: v.float().mean().item() for k, v in self.key_pose_hits(batch)[0].items()}


# ----------------------------------------------------------------------------------------------
# Algorithm 1: foresight-driven failure detection and self-correction
# ----------------------------------------------------------------------------------------------

@dataclass
class StepOutcome:
    action: dict  # a, as executed (position [3], quaternion [4], gripper_open, avoid_collisions)
    d: float  # distance(foresight, observation): Eq. (8)'s Chamfer in m^2 with the paper's detector, a share
    # of points in [0, 1] with visible_outlier_distance or object_outlier_distance (evaluate.py's default)
    distance: str  # what gave d: "chamfer_distance" (Eq. 8) or the __name__ of the `distance` given
    rolled_back: bool  # d > tau
    rollback_action: dict | None  # a^- + eps when rolled back
    observation: object  # the last observation: after the rollback when there was one
    predicted_points: torch.Tensor  # [N,3] means of Omega+
    observed_points: torch.Tensor  # [P,3] the post-execution cloud P+


def rollback_target(a_prev: dict, noise: float, bounds, generator: torch.Generator | None = None) -> dict:
    """a^- + eps: eps ~ N(0, 1) x noise on the position, kept inside the workspace."""
    position = torch.as_tensor(a_prev["position"], dtype=torch.float32)
    eps = torch.randn(3, generator=generator) * noise
    b = _as_bounds(bounds, position)
    target = dict(a_prev)
    target["position"] = torch.minimum(torch.maximum(position + eps, b[0]), b[1] - 1e-6)
    return target


@torch.no_grad()
def self_correcting_step(policy: ForesightPolicy, o: dict, a_prev: dict, execute, observe_cloud,
                         tau: float, generator: torch.Generator | None = None, act=None,
                         distance=None) -> StepOutcome:
    """One key-pose step of Algorithm 1.

    policy: a ForesightPolicy; o: the pre-execution observation as a batch of one
    (train.policy_batch: voxels, points, tokens q, proprio p, gripper pose; optionally a
    foresight_mask [1,N] of the Gaussians that count for d, which must match what observe_cloud
    keeps, e.g. both without the robot's own body); a_prev: the
    previous action a^- (the pose the arm was at before this step) as a dict with position [3],
    quaternion [4], gripper_open, avoid_collisions; execute(action dict) -> raw observation;
    observe_cloud(raw observation) -> [P,3] world points; tau: the threshold on d. `act`, when
    given, replaces f_action in line 4 (act() -> the same dict as policy.decode, batch of one):
    the scheme wraps any policy, as the paper says. `distance`, when given, replaces Eq. (8) in
    line 14: distance(P_tilde, P_plus, o_plus) -> float (e.g. visible_outlier_distance).
    """
    if "foresight_mask" in o and not bool(o["foresight_mask"][0].any()):  # refused before the arm moves
        raise ValueError("o['foresight_mask'] selects no Gaussian: there is no foresight to compare with P+")
    # 1: Initialize previous action a^-  (the argument a_prev)
    # 2: Pre-execution observation o, p, q  (the argument o)
    # 3: Feature extraction z <- f_sem(o)
    z = policy.f_sem(o["voxels"])
    # 4: Action generation a <- f_action(z, q, p)
    a = policy.decode(policy.f_action(z, o["tokens"], o["proprio"])) if act is None else act()
    # 5: Action execution and post-execution observation:
    # 6: Execute a
    action = {"position": a["position"][0], "quaternion": a["quaternion"][0],
              "gripper_open": bool(a["gripper_open"][0] > 0.5), "avoid_collisions": bool(a["avoid_collisions"][0])}
    o_plus = execute(action)
    # 7: Observe o+  (returned by execute)
    # 8: Estimate point cloud from observation: P+ <- o+
    P_plus = observe_cloud(o_plus)
    # 9: Foresight prediction
    # 10: Estimate current Gaussians Omega <- f_cur(o, a)   (f_reg, Eq. 1)
    Omega = policy.f_reg(z, o["points"], o["point_colors"])
    # 11: Predict future Gaussians Omega+ <- f_pre(Omega, a)   (f_predict, Eq. 5-6)
    Omega_plus = policy.f_predict(Omega, o["gripper_pose"], gripper_was_open(o),
                                  a["position"], a["quaternion"], a["gripper_open"])
    # 12: Predict point cloud from Gaussians: P~ <- Omega+
    P_tilde = Omega_plus["means"][0]
    if "foresight_mask" in o:  # e.g. without the robot's own points
        P_tilde = P_tilde[o["foresight_mask"][0]]
    # 13: Failure detection and self-correction
    # 14: Estimate distance d <- D(P~, P+)   (Eq. 8, or the variant given as `distance`)
    if distance is None:
        d = float(chamfer_distance(P_tilde, P_plus.to(P_tilde)))
    else:
        d = float(distance(P_tilde, P_plus.to(P_tilde), o_plus))
    rollback, observation = None, o_plus
    # 15: if d > tau then
    if d > tau:
        # 16: execute a^- + eps
        rollback = rollback_target(a_prev, policy.cfg.rollback_noise, policy.cfg.bounds, generator)
        observation = execute(rollback)
    # 17: end if
    used = "chamfer_distance" if distance is None else getattr(distance, "__name__", type(distance).__name__)
    return StepOutcome(action=action, d=d, distance=used, rolled_back=rollback is not None, rollback_action=rollback,
                       observation=observation, predicted_points=P_tilde, observed_points=P_plus)


# ==============================================================================================
# Plumbing: the input checks and the fast exact nearest-neighbour search the method calls
# ==============================================================================================


# ----------------------------------------------------------------------------------------------
# Input checks: every public function says which argument is wrong
# ----------------------------------------------------------------------------------------------

def _check(name: str, x: torch.Tensor, shape: tuple, finite: bool = True, floating: bool = False,
           like: tuple | None = None) -> None:
    """Raise ValueError unless `x` is a tensor of `shape` (None = any size; a leading ... = any
    leading dimensions) with finite values; `floating`: of a floating-point dtype; `like` = (name,
    tensor): of that tensor's dtype and device (torch would fail later without naming either)."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    any_lead = shape[:1] == (...,)  # (..., 3): any leading dimensions, then 3
    dims = shape[1:] if any_lead else shape
    rank_ok = x.dim() >= len(dims) if any_lead else x.dim() == len(dims)
    sizes_ok = all(s is None or s == d for s, d in zip(dims, x.shape[x.dim() - len(dims):]))
    if not (rank_ok and sizes_ok):
        want = "[" + ",".join("..." if s is ... else "*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(x.shape)}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor (e.g. {name}.float()), got {x.dtype}")
    if like is not None and (x.dtype != like[1].dtype or x.device != like[1].device):
        raise ValueError(f"{name} is {x.dtype} on {x.device} but {like[0]} is {like[1].dtype} on "
                         f"{like[1].device}; pass them alike (e.g. {name}.to({like[0]}))")
    if finite and x.is_floating_point() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def _check_camera(camera) -> None:
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be an sgf.Camera, got {type(camera).__name__}")


def _check_mask(name: str, mask: torch.Tensor, camera: Camera) -> None:
    _check(name, mask, (camera.height, camera.width))
    if mask.dtype != torch.bool:  # ~ of an integer mask is bitwise: ~1 = -2, still "hidden"
        raise ValueError(f"{name} must be a bool mask, got {mask.dtype}")


def _check_resolution(resolution) -> int:
    """The voxel grid's R as an int: 2.7 is refused, not truncated to 2."""
    try:
        R = operator.index(resolution)  # int or numpy integer; not a float, not a string
    except TypeError:
        R = None
    if R is None or isinstance(resolution, bool) or R <= 0:
        raise ValueError(f"resolution must be a positive integer, got {resolution!r}")
    return R


def _as_bounds(bounds, like: torch.Tensor) -> torch.Tensor:
    """Workspace bounds as a [2,3] tensor (min row, max row) on the device and dtype of `like`."""
    try:
        b = torch.as_tensor(bounds, dtype=like.dtype, device=like.device).reshape(-1)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"bounds must be 6 numbers (xyz min, xyz max): {e}") from None
    if b.numel() != 6:
        raise ValueError(f"bounds must hold 6 numbers (xyz min, xyz max), got {b.numel()}")
    b = b.reshape(2, 3)
    if not bool((b[1] > b[0]).all()):
        raise ValueError(f"bounds must have max > min on every axis, got {b.tolist()}")
    return b


_POSITIVE_INTS = ("image_size", "n_views", "render_views", "voxel_resolution", "n_gaussians", "encoder_channels",
                  "patch_size", "n_latents", "latent_dim", "n_heads", "max_tokens", "rotation_bins", "feature_dim",
                  "n_semantic_classes", "hidden_dim", "batch_size", "iterations", "foresight_batch")
_COUNTS = ("n_layers", "max_rollbacks", "foresight_iterations", "foresight_rollouts")  # integers >= 0
_POSITIVE = ("lr", "min_scale", "max_scale", "max_offset", "residual_bound", "foresight_lr")
_NOT_NEGATIVE = ("grad_clip", "lambda_still", "lambda_flow")
_FRACTIONS = ("phase1_fraction", "warmup_fraction", "aug_red_blue")


def _check_config(cfg) -> None:
    """Refuse Config values no run can use, naming the field (a bad --set stops before anything runs)."""
    for name in cfg.__dataclass_fields__:
        v = getattr(cfg, name)
        if type(v) is float and not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    rules = ((_POSITIVE_INTS, lambda v: type(v) is int and v >= 1, "be a positive integer"),
             (_COUNTS, lambda v: type(v) is int and v >= 0, "be a non-negative integer"),
             (_POSITIVE, lambda v: v > 0, "be positive"), (_NOT_NEGATIVE, lambda v: v >= 0, "be >= 0"),
             (_FRACTIONS, lambda v: 0.0 <= v <= 1.0, "lie in [0, 1]"))
    for names, ok, want in rules:
        for name in names:
            if not ok(getattr(cfg, name)):
                raise ValueError(f"{name} must {want}, got {getattr(cfg, name)!r}")
    for problem, message in ((cfg.min_scale > cfg.max_scale, f"min_scale {cfg.min_scale} exceeds max_scale {cfg.max_scale}"),
                             (cfg.render_views > cfg.n_views, f"render_views {cfg.render_views} exceeds n_views {cfg.n_views}"),
                             (cfg.latent_dim % cfg.n_heads, f"latent_dim {cfg.latent_dim} is not a multiple of n_heads "
                                                            f"{cfg.n_heads}"),
                             (cfg.voxel_resolution % 2,
                              f"voxel_resolution must be even (f_sem halves it), got {cfg.voxel_resolution}"),
                             (len(cfg.bounds) != 6 or not all(lo < hi for lo, hi in zip(cfg.bounds[:3], cfg.bounds[3:])),
                              f"bounds must be (xmin, ymin, zmin, xmax, ymax, zmax) with min < max, got {cfg.bounds!r}")):
        if problem:
            raise ValueError(message)


# ----------------------------------------------------------------------------------------------
# Exact nearest neighbours for chamfer_distance (plumbing: a uniform grid, then the plain scan)
# ----------------------------------------------------------------------------------------------

# Speed: the nearest of M points is found in a uniform grid of cells of side h (points sorted by
# cell). Every point outside the block of (2r+1)^3 cells around a query's cell is at least
# `margin` away: the query's distance to the grid's cells beyond the block's faces (>= r h from
# inside the grid). So if the nearest point inside the block is closer than that, it is the
# nearest of all; queries that find nothing that close try a wider block, then the plain scan.
# Exact either way: the grid only decides which points to compare.

CHAMFER_CHUNK_ELEMENTS = 2 ** 22  # ~16 MB of float32 distances per nearest-neighbour chunk (the scan holds two)
CHAMFER_GRID_MIN_PAIRS = 2 ** 21  # below N x M = 1448^2 the scan is as fast as the grid (measured)
CHAMFER_CELL_OCCUPANCY = 1.5  # target points in a point's cell (measured: 1 to 2 are equally fast)
CHAMFER_RINGS = (1, 2, 4, 8)  # block half-widths r, in cells, tried before the scan
CHAMFER_CELLS_PER_POINT = 64  # at most this many cells (with the padding) per point of y
CHAMFER_CELL_GROWTH = 1.25  # the cell size grows by this factor until the grid has at most its cells
CHAMFER_OCCUPANCY_TOLERANCE = 0.15  # |log(occupancy / target)| below this ends the search for the cell size
CHAMFER_GRID_MAX_SHARE = 0.1  # a block may hold this share of y (a pair costs ~10x a scanned one)


def _nearest_scan(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """For each row of x [N,3] the index of its nearest row of y [M,3], scanning all of y in
    chunks of x; ties go to the lowest index of y, as in a loop.

    Distances are summed from the coordinate differences, (dx^2 + dy^2) + dz^2, as the loop and
    the grid's blocks do: the faster |a|^2 - 2 a.b + |b|^2 by matrix product rounds differently
    in different columns of the BLAS kernel, so copies of one point did not tie (the grid test's
    seed=0 example picked y[12] of 13 copies on one machine, y[0] on another).
    Two distance buffers are reused for every chunk: allocating fresh [chunk, M] blocks each time
    lets the C allocator's heap grow towards N x M (measured: 1.1 GB at 16384 points)."""
    x, y = x.detach(), y.detach()
    with torch.no_grad():
        yT = y.T.contiguous()  # [3,M]
        step = max(1, CHAMFER_CHUNK_ELEMENTS // max(y.shape[0], 1))
        buffer = torch.empty(2, min(step, x.shape[0]), y.shape[0], dtype=x.dtype, device=x.device)
        index = torch.empty(x.shape[0], dtype=torch.long, device=x.device)
        for start in range(0, x.shape[0], step):
            chunk = x[start:start + step]
            d, axis = buffer[0, : chunk.shape[0]], buffer[1, : chunk.shape[0]]  # [c,M] each
            torch.sub(chunk[:, :1], yT[:1], out=d).mul_(d)
            for k in (1, 2):
                torch.sub(chunk[:, k:k + 1], yT[k:k + 1], out=axis)
                d.add_(axis.mul_(axis))  # a product then a sum, never fused: the same bits in every column
            torch.argmin(d, 1, out=index[start:start + chunk.shape[0]])
        return index


def _cell_grid(y: torch.Tensor, pad: int):
    """A grid for the float64 cloud y [M,3], `pad` empty cells around it: (origin [3], cell side
    h, interior cells per axis G [3]) with about CHAMFER_CELL_OCCUPANCY points in a point's
    cell, or None where a grid would not beat the scan (all points in one spot, or most in a few
    cells: a tight cluster beside a far outlier, a few points repeated many times)."""
    M = y.shape[0]
    origin, extent = y.min(0).values, y.max(0).values - y.min(0).values
    if float(extent.max()) == 0.0:
        return None
    max_cells = max(CHAMFER_CELLS_PER_POINT * M, (2 * pad + 2) ** 3)
    h = float(extent.max()) / M ** (1 / 3)  # one point per cell if y filled its bounding cube
    for step in range(6):  # occupancy grows as h^3 in a volume, h^2 on a surface: a few steps
        while math.prod(math.floor(e / h) + 1 + 2 * pad for e in extent.tolist()) > max_cells:
            h *= CHAMFER_CELL_GROWTH
        G = torch.floor(extent / h).long() + 1  # [3]
        cell = torch.minimum(torch.floor((y - origin) / h).long(), G - 1)  # [M,3]
        counts = torch.unique((cell[:, 0] * G[1] + cell[:, 1]) * G[2] + cell[:, 2], return_counts=True)[1]
        occupancy = float((counts.double() ** 2).sum()) / M  # mean size of a point's own cell
        if step == 5 or abs(math.log(occupancy / CHAMFER_CELL_OCCUPANCY)) < CHAMFER_OCCUPANCY_TOLERANCE:
            break
        h *= (CHAMFER_CELL_OCCUPANCY / occupancy) ** (1 / 3)
    if 3 ** 3 * occupancy > CHAMFER_GRID_MAX_SHARE * M:  # a typical 3x3x3-cell block would hold too much of y
        return None
    return origin, h, G


def _nearest_in_blocks(x, cell, r, padded, cell_start, sorted_y, by_cell):
    """For queries x [3,Q] (one row per axis) in padded cells `cell` [Q,3]: the squared distance
    to, and index of, the nearest y in the (2r+1)^3 cells around each (inf and M where the block
    is empty or holds more than CHAMFER_GRID_MAX_SHARE of y). The 2r+1 cells along the last axis
    have consecutive ids, so a block is (2r+1)^2 runs of sorted_y [3,M]; candidates are taken in
    chunks of about CHAMFER_CHUNK_ELEMENTS / 4 (axis-major rows: a [3,n] difference sums ~3x
    faster than an [n,3] one)."""
    Q, M, device = x.shape[1], sorted_y.shape[1], x.device
    offset = torch.arange(-r, r + 1, device=device)
    di, dj = (o.reshape(1, -1) for o in torch.meshgrid(offset, offset, indexing="ij"))  # [1,B] each
    run = ((cell[:, :1] + di) * padded[1] + cell[:, 1:2] + dj) * padded[2] + cell[:, 2:]  # [Q,B]
    run_start = torch.take(cell_start, run - r)  # [Q,B] first point of the run's first cell
    run_length = torch.take(cell_start, run + r + 1) - run_start  # [Q,B]
    affordable = run_length.sum(1) <= CHAMFER_GRID_MAX_SHARE * M  # [Q] others are left to the scan
    run_length = run_length * affordable[:, None]
    per_query = run_length.sum(1)  # [Q] candidates
    best = torch.full((Q,), math.inf, dtype=x.dtype, device=device)
    best_index = torch.full((Q,), M, dtype=torch.long, device=device)
    before = torch.cumsum(per_query, 0) - per_query  # [Q] candidates of the queries before
    first = 0
    while first < Q:
        last = max(first + 1, int(torch.searchsorted(before, before[first] + CHAMFER_CHUNK_ELEMENTS // 4)))
        lengths = run_length[first:last].reshape(-1)  # [q*B]
        n = int(lengths.sum())
        run_of = torch.repeat_interleave(lengths, output_size=n)  # [n] each candidate's run
        run_first = torch.cumsum(lengths, 0) - lengths  # [q*B] the run's first candidate
        shift = run_start[first:last].reshape(-1) - run_first  # [q*B] sorted_y index - candidate index
        position = torch.arange(n, device=device) + shift[run_of]  # [n] into sorted_y
        owner = torch.repeat_interleave(per_query[first:last], output_size=n)  # [n] query, 0..q-1
        diff = x[:, first:last].index_select(1, owner).sub_(sorted_y.index_select(1, position))  # [3,n]
        d = diff.mul_(diff).sum(0)  # [n]
        chunk_best = torch.full((last - first,), math.inf, dtype=x.dtype, device=device)
        chunk_best.scatter_reduce_(0, owner, d, "amin")  # [q]
        is_best = torch.nonzero(d == chunk_best.index_select(0, owner)).squeeze(1)
        best_index[first:last].scatter_reduce_(0, owner[is_best], by_cell[position[is_best]], "amin")  # ties: lowest
        best[first:last] = chunk_best
        first = last
    return best, best_index


def _nearest_grid(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """_nearest_scan's answer for x [N,3], y [M,3] from a grid over y (see above); ties go to
    the lowest index of y, as in a loop. Falls back to the scan where the grid cannot help."""
    pad = max(CHAMFER_RINGS)  # empty cells around the grid: every block stays inside it
    x64, y64 = x.detach().double(), y.detach().double()  # cell arithmetic in float64
    grid = _cell_grid(y64, pad)
    if grid is None:
        return _nearest_scan(x, y)
    origin, h, G = grid
    with torch.no_grad():
        # y sorted by cell; the points of cell c are sorted_y[:, cell_start[c]:cell_start[c + 1]]
        padded = G + 2 * pad  # [3]
        cell_of_y = torch.minimum(torch.floor((y64 - origin) / h).long(), G - 1) + pad  # [M,3]
        cell_id = (cell_of_y[:, 0] * padded[1] + cell_of_y[:, 1]) * padded[2] + cell_of_y[:, 2]  # [M]
        by_cell = torch.sort(cell_id, stable=True).indices  # [M]
        sorted_y = y.detach()[by_cell].T.contiguous()  # [3,M]
        cell_start = torch.zeros(int(padded.prod()) + 1, dtype=torch.long, device=y.device)
        cell_start[1:] = torch.cumsum(torch.bincount(cell_id, minlength=int(padded.prod())), 0)
        # each query's cell, clamped into the grid (a query outside it searches the border), and
        # its distance to the grid's box along each axis (0 inside)
        cell_of_x = torch.minimum(torch.floor((x64 - origin) / h).clamp(min=0).long(), G - 1)  # [N,3]
        outside = (origin - x64).clamp(min=0) + (x64 - (origin + G * h)).clamp(min=0)  # [N,3]

        index = torch.empty(x.shape[0], dtype=torch.long, device=x.device)
        todo = torch.arange(x.shape[0], device=x.device)
        for r in CHAMFER_RINGS:
            best, best_index = _nearest_in_blocks(x.detach()[todo].T.contiguous(), cell_of_x[todo] + pad, r,
                                                  padded, cell_start, sorted_y, by_cell)
            # margin^2: squared distance from the query to the grid's cells beyond each face of
            # the block (inf where there are none); every point outside the block is that far
            cell, query, outside2 = cell_of_x[todo], x64[todo], outside[todo] ** 2  # [Q,3] each
            below = torch.where(cell - r >= 1, query - (origin + (cell - r) * h), math.inf)
            above = torch.where(cell + r <= G - 2, origin + (cell + r + 1) * h - query, math.inf)
            beyond_face2 = torch.minimum(below, above) ** 2 + outside2.sum(1, keepdim=True) - outside2  # [Q,3]
            margin2 = beyond_face2.amin(1)  # [Q]
            found = best.double() * (1 + 1e-6) < margin2  # [Q]; 1e-6: rounding of best
            index[todo[found]] = best_index[found]
            todo = todo[~found]
            if todo.numel() == 0:
                return index
        index[todo] = _nearest_scan(x[todo], y)
        return index


def nearest_neighbours(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """For each row of x [N,3] the index of its nearest row of y [M,3]: the grid for large
    clouds, the scan for small ones."""
    if x.shape[0] * y.shape[0] < CHAMFER_GRID_MIN_PAIRS:
        return _nearest_scan(x, y)
    return _nearest_grid(x, y)
