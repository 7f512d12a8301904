"""Slow, obviously-correct references for the fast routines in sgf.py.

Each oracle follows the written rule (DESIGN.md, the 3DGS rasteriser, PerAct's voxel grid) as
literally as it can, with loops where loops are clearer. None of them calls sgf's routines, so a
test that compares the two compares two independent readings of the same specification.

- render_loop: per pixel, per Gaussian alpha blending in float64 (not differentiable);
- render_dense: every Gaussian against every pixel with a cumulative product, differentiable
  (the benchmark's baseline);
- chamfer_loop: Eq. (8) as a double loop, differentiable;
- voxelize_loop: PerAct's 10-channel grid, one point at a time.
"""
from __future__ import annotations

import math

import numpy as np
import torch

# The 3DGS rasteriser's constants (forward.cu / auxiliary.h), restated here on purpose. Names as in
# the paper: alpha_i is a Gaussian's opacity, omega_i its weight at a pixel (3DGS's "alpha").
MAX_OMEGA = 0.99
MIN_OMEGA = 1.0 / 255.0
MIN_TRANSMITTANCE = 1e-4
EWA_LOWPASS = 0.3  # px^2
NEAR_Z = 0.01
FRUSTUM_CLAMP = 1.3


def _np64(x: torch.Tensor) -> np.ndarray:
    return x.detach().to(torch.float64).cpu().numpy()


def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """One (w, x, y, z) quaternion (normalised here) -> 3x3 rotation matrix (column vectors)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def hamilton_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product a * b of (w, x, y, z) quaternions, a: [4], b: [N,4] -> [N,4]."""
    aw, av = a[0], a[1:]
    bw, bv = b[:, 0], b[:, 1:]
    return np.concatenate([(aw * bw - bv @ av)[:, None],
                           aw * bv + bw[:, None] * av + np.cross(av, bv)], 1)


# ----------------------------------------------------------------------------------------------
# Renderer: per-pixel loop
# ----------------------------------------------------------------------------------------------

def project_gaussians_loop(means, quats, scales, camera):
    """Per Gaussian: (camera z, index, u, v, 2x2 covariance Sigma' in px^2), front to back.

    Gaussians at camera z <= NEAR_Z are dropped.
    """
    mu, q, s = _np64(means), _np64(quats), _np64(scales)
    K, T = _np64(camera.K), _np64(camera.world_to_camera)
    H, W = camera.height, camera.width
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Wrot, wt = T[:3, :3], T[:3, 3]
    lim_x = FRUSTUM_CLAMP * W / (2 * fx)
    lim_y = FRUSTUM_CLAMP * H / (2 * fy)
    splats = []
    for i in range(mu.shape[0]):
        t = Wrot @ mu[i] + wt  # camera frame
        if t[2] <= NEAR_Z:
            continue
        R = quat_to_matrix_np(q[i])
        S = np.diag(s[i])
        Sigma = R @ S @ S.T @ R.T  # 3DGS Eq. (6)
        tx = min(lim_x, max(-lim_x, t[0] / t[2])) * t[2]  # clamped only inside J
        ty = min(lim_y, max(-lim_y, t[1] / t[2])) * t[2]
        J = np.array([[fx / t[2], 0.0, -fx * tx / t[2] ** 2],
                      [0.0, fy / t[2], -fy * ty / t[2] ** 2]])
        Sigma2 = J @ Wrot @ Sigma @ Wrot.T @ J.T + EWA_LOWPASS * np.eye(2)  # 3DGS Eq. (5)
        u = fx * t[0] / t[2] + cx  # the mean projects unclamped
        v = fy * t[1] / t[2] + cy
        splats.append((t[2], i, u, v, Sigma2))
    splats.sort(key=lambda e: e[0])  # front to back by camera z
    return splats


def render_loop(means, quats, scales, opacities, colors, camera, features=None):
    """The 3DGS rules, one pixel and one Gaussian at a time, in float64. Returns
    dict(rgb [H,W,C], coverage [H,W], depth [H,W][, features [H,W,F]]) as float64 tensors."""
    alpha, col = _np64(opacities), _np64(colors)
    feat = None if features is None else _np64(features)
    H, W = camera.height, camera.width
    splats = project_gaussians_loop(means, quats, scales, camera)
    conics = [np.linalg.inv(S2) for (_, _, _, _, S2) in splats]
    rgb = np.zeros((H, W, col.shape[1]))
    alpha_img = np.zeros((H, W))
    depth = np.zeros((H, W))
    feat_img = None if feat is None else np.zeros((H, W, feat.shape[1]))
    for r in range(H):
        for c in range(W):
            px, py = c + 0.5, r + 0.5  # pixel centre
            T = 1.0  # transmittance
            for (z, i, u, v, _), conic in zip(splats, conics):
                d = np.array([px - u, py - v])
                omega = min(MAX_OMEGA, alpha[i] * math.exp(-0.5 * d @ conic @ d))  # Eq. (2)
                if omega < MIN_OMEGA:
                    continue
                T_next = T * (1 - omega)
                if T_next < MIN_TRANSMITTANCE:
                    break  # this Gaussian is not added, and nothing behind it
                w = omega * T
                rgb[r, c] += w * col[i]
                alpha_img[r, c] += w
                depth[r, c] += w * z
                if feat is not None:
                    feat_img[r, c] += w * feat[i]
                T = T_next
    out = {"rgb": torch.from_numpy(rgb), "coverage": torch.from_numpy(alpha_img),
           "depth": torch.from_numpy(depth)}
    if feat is not None:
        out["features"] = torch.from_numpy(feat_img)
    return out


# ----------------------------------------------------------------------------------------------
# Renderer: dense and vectorised (every Gaussian against every pixel), differentiable
# ----------------------------------------------------------------------------------------------

def _quat_to_matrix_torch(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


def render_dense(means, quats, scales, opacities, colors, camera, features=None):
    """Same signature and output as sgf.render_gaussians; memory and time grow as pixels x N."""
    dtype, device = means.dtype, means.device
    K = camera.K.to(dtype=dtype, device=device)
    Tcw = camera.world_to_camera.to(dtype=dtype, device=device)
    H, W = camera.height, camera.width
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Wrot = Tcw[:3, :3]
    t_all = means @ Wrot.T + Tcw[:3, 3]  # [N,3] camera frame
    keep = torch.nonzero(t_all[:, 2] > NEAR_Z).squeeze(1)
    keep = keep[torch.argsort(t_all[keep, 2])]  # front to back
    t = t_all[keep]  # [n,3]
    R = _quat_to_matrix_torch(quats[keep])  # [n,3,3]
    RS = R * scales[keep][:, None, :]  # R S
    Sigma = RS @ RS.transpose(1, 2)  # [n,3,3]
    z = t[:, 2]
    lim_x = FRUSTUM_CLAMP * W / (2 * fx)
    lim_y = FRUSTUM_CLAMP * H / (2 * fy)
    tx = torch.minimum(torch.maximum(t[:, 0] / z, -lim_x), lim_x) * z
    ty = torch.minimum(torch.maximum(t[:, 1] / z, -lim_y), lim_y) * z
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / z ** 2,
                     zero, fy / z, -fy * ty / z ** 2], -1).reshape(-1, 2, 3)  # [n,2,3]
    JW = J @ Wrot
    S2 = JW @ Sigma @ JW.transpose(1, 2) + EWA_LOWPASS * torch.eye(2, dtype=dtype, device=device)
    a, b, c = S2[:, 0, 0], S2[:, 0, 1], S2[:, 1, 1]
    det = a * c - b * b
    ia, ib, ic = c / det, -b / det, a / det  # inverse of [[a, b], [b, c]]
    u = fx * t[:, 0] / z + cx
    v = fy * t[:, 1] / z + cy
    rows, cols = torch.meshgrid(torch.arange(H, dtype=dtype, device=device),
                                torch.arange(W, dtype=dtype, device=device), indexing="ij")
    px = (cols.reshape(-1) + 0.5)[:, None]  # [P,1]
    py = (rows.reshape(-1) + 0.5)[:, None]
    dx, dy = px - u, py - v  # [P,n]
    power = -0.5 * (ia * dx * dx + 2 * ib * dx * dy + ic * dy * dy)
    omega = torch.clamp(opacities[keep] * torch.exp(power), max=MAX_OMEGA)  # [P,n]
    omega = torch.where(omega >= MIN_OMEGA, omega, torch.zeros_like(omega))
    T_after = torch.cumprod(1 - omega, dim=1)  # transmittance after each Gaussian
    T_before = torch.cat([torch.ones_like(T_after[:, :1]), T_after[:, :-1]], 1)
    # T_after only falls, so "stop before the first Gaussian that takes T below 1e-4" keeps a prefix
    w = omega * T_before * (T_after >= MIN_TRANSMITTANCE).to(dtype)  # [P,n]
    out = {"rgb": (w @ colors[keep]).reshape(H, W, -1),
           "coverage": w.sum(1).reshape(H, W),
           "depth": (w @ z).reshape(H, W)}
    if features is not None:
        out["features"] = (w @ features[keep]).reshape(H, W, -1)
    return out


# ----------------------------------------------------------------------------------------------
# Chamfer distance, Eq. (8)
# ----------------------------------------------------------------------------------------------

def chamfer_loop(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """mean_i min_j |x_i - y_j|^2 + mean_j min_i |x_i - y_j|^2, one pair at a time."""
    def one_way(a, b):
        total = 0.0
        for i in range(a.shape[0]):
            best = None
            for j in range(b.shape[0]):
                d = ((a[i] - b[j]) ** 2).sum()
                if best is None or d < best:
                    best = d
            total = total + best
        return total / a.shape[0]
    return one_way(x, y) + one_way(y, x)


def chamfer_np(x, y) -> float:
    """Eq. (8) in float64 numpy over every pair at once: mean nearest squared distance both ways
    (arrays or tensors [N,3], [M,3]; for clouds of up to a few thousand points)."""
    x, y = _np64(torch.as_tensor(x)), _np64(torch.as_tensor(y))
    d = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)  # [N,M]
    return float(d.min(1).mean() + d.min(0).mean())


# ----------------------------------------------------------------------------------------------
# PerAct's voxel grid
# ----------------------------------------------------------------------------------------------

def voxelize_loop(points, colors, bounds, R):
    """[10,R,R,R] float64: mean xyz, mean rgb, voxel index / (R-1), occupancy (axes x, y, z).

    A point p is kept when min <= p < max on every axis; its voxel is floor((p-min)/(max-min)*R).
    """
    P, C = _np64(points), _np64(colors)
    b = np.asarray(bounds, dtype=np.float64).reshape(2, 3)
    lo, hi = b[0], b[1]
    sums = np.zeros((R, R, R, 6))
    count = np.zeros((R, R, R))
    for p, c in zip(P, C):
        if not all(lo[k] <= p[k] < hi[k] for k in range(3)):
            continue
        idx = [min(R - 1, int(math.floor((p[k] - lo[k]) / (hi[k] - lo[k]) * R))) for k in range(3)]
        sums[idx[0], idx[1], idx[2], :3] += p
        sums[idx[0], idx[1], idx[2], 3:] += c
        count[idx[0], idx[1], idx[2]] += 1
    grid = np.zeros((10, R, R, R))
    for i in range(R):
        for j in range(R):
            for k in range(R):
                n = count[i, j, k]
                if n > 0:
                    grid[0:6, i, j, k] = sums[i, j, k] / n
                    grid[9, i, j, k] = 1.0
                grid[6:9, i, j, k] = np.array([i, j, k]) / (R - 1)
    return torch.from_numpy(grid)


# ----------------------------------------------------------------------------------------------
# PyBullet's own renderer: the reference for the camera conversion
# ----------------------------------------------------------------------------------------------

TABLETOP_BOXES = (  # (centre xyz, half extents, rgba): boxes standing on the table top z = 0
    ((0.00, 0.00, 0.04), (0.04, 0.04, 0.04), (0.9, 0.1, 0.1, 1)),
    ((0.12, 0.06, 0.025), (0.025, 0.05, 0.025), (0.1, 0.8, 0.2, 1)),
    ((-0.10, 0.10, 0.06), (0.03, 0.03, 0.06), (0.2, 0.3, 0.9, 1)),
)


def pybullet_tabletop(width=64, height=64, eye=(0.0, -0.55, 0.6), target=(0.0, 0.0, 0.02),
                      fov=60.0, near=0.05, far=5.0, boxes=TABLETOP_BOXES):
    """Render a table (top at z = 0) with `boxes` through ER_TINY_RENDERER.

    Returns dict(view, projection, rgb [H,W,3] uint8, depth_buffer [H,W] float32 in [0,1],
    segmentation [H,W] int (body id per pixel; the table is body 0, box k is body k+1)).
    """
    import pybullet as p
    cid = p.connect(p.DIRECT)
    try:
        table_v = p.createVisualShape(p.GEOM_BOX, halfExtents=[3.0, 3.0, 0.01],
                                      rgbaColor=[0.6, 0.5, 0.35, 1], physicsClientId=cid)
        p.createMultiBody(baseMass=0, baseVisualShapeIndex=table_v, basePosition=[0, 0, -0.01],
                          physicsClientId=cid)
        for centre, half, rgba in boxes:
            v = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), rgbaColor=list(rgba),
                                    physicsClientId=cid)
            p.createMultiBody(baseMass=0, baseVisualShapeIndex=v, basePosition=list(centre),
                              physicsClientId=cid)
        view = p.computeViewMatrix(eye, target, [0, 0, 1], physicsClientId=cid)
        proj = p.computeProjectionMatrixFOV(fov, width / height, near, far, physicsClientId=cid)
        _, _, rgba, depth, seg = p.getCameraImage(width, height, view, proj,
                                                  renderer=p.ER_TINY_RENDERER, physicsClientId=cid)
    finally:
        p.disconnect(cid)
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
    return {"view": view, "projection": proj, "rgb": rgba[..., :3],
            "depth_buffer": np.asarray(depth, dtype=np.float32).reshape(height, width),
            "segmentation": np.asarray(seg).reshape(height, width)}
