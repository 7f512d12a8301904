"""sgf's geometry: quaternions, Euler angles, rotation bins, cameras, point clouds, voxels."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import oracles
import sgf
import synthetic
import tasks
import train

D = torch.float64
quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: sum(v * v for v in q) > 1e-2)


def rodrigues(q) -> torch.Tensor:
    """Rotation by angle theta about axis n, from q = (cos theta/2, sin theta/2 n)."""
    q = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    theta = 2 * math.atan2(np.linalg.norm(q[1:]), q[0])
    n = q[1:] / max(np.linalg.norm(q[1:]), 1e-300)
    N = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return torch.from_numpy(np.eye(3) * math.cos(theta) + math.sin(theta) * N
                            + (1 - math.cos(theta)) * np.outer(n, n))


def euler_matrix(e_deg) -> torch.Tensor:
    """Extrinsic xyz (scipy 'xyz'): rotate about world x, then y, then z: R = Rz Ry Rx."""
    x, y, z = np.radians(e_deg)
    Rx = np.array([[1, 0, 0], [0, math.cos(x), -math.sin(x)], [0, math.sin(x), math.cos(x)]])
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rz = np.array([[math.cos(z), -math.sin(z), 0], [math.sin(z), math.cos(z), 0], [0, 0, 1]])
    return torch.from_numpy(Rz @ Ry @ Rx)


def geodesic_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> float:
    c = ((Ra.T @ Rb).trace().item() - 1) / 2
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def same_rotation(qa: torch.Tensor, qb: torch.Tensor, tol=1e-9) -> bool:
    """q and -q are the same rotation."""
    return abs(abs(float(qa @ qb) / float(qa.norm() * qb.norm())) - 1) < tol


# ----------------------------------------------------------------------------------------------
# Quaternions
# ----------------------------------------------------------------------------------------------

@settings(deadline=None)
@given(q=quaternions)
def test_quat_to_matrix_is_the_axis_angle_rotation(q):
    R = sgf.quat_to_matrix(torch.tensor(q, dtype=D))
    assert torch.allclose(R, rodrigues(q), atol=1e-12)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=D), atol=1e-12)
    assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)


@settings(deadline=None)
@given(q=quaternions)
def test_quat_matrix_round_trip(q):
    q = torch.tensor(q, dtype=D)
    back = train.matrix_to_quat(sgf.quat_to_matrix(q))
    assert back[0] >= 0
    assert back.norm().item() == pytest.approx(1.0, abs=1e-12)
    assert same_rotation(back, q)
    assert torch.allclose(sgf.quat_to_matrix(back), sgf.quat_to_matrix(q), atol=1e-12)


def test_matrix_to_quat_near_180_degrees():
    # w ~ 0: the trace-based formula is ill-conditioned here, Shepperd's branch must not be
    for q in ([0.0, 1.0, 0.0, 0.0], [1e-9, 0.0, 0.6, 0.8], [0.0, 0.6, 0.0, -0.8]):
        q = torch.tensor(q, dtype=D)
        back = train.matrix_to_quat(sgf.quat_to_matrix(q))
        assert torch.allclose(sgf.quat_to_matrix(back), sgf.quat_to_matrix(q), atol=1e-12)


def test_matrix_to_quat_batched():
    q = torch.randn(5, 7, 4, dtype=D, generator=torch.Generator().manual_seed(0))
    back = train.matrix_to_quat(sgf.quat_to_matrix(q))
    assert back.shape == (5, 7, 4)
    assert torch.allclose(sgf.quat_to_matrix(back), sgf.quat_to_matrix(q), atol=1e-12)


@settings(deadline=None)
@given(a=quaternions, b=quaternions)
def test_quat_product_is_matrix_product(a, b):
    a, b = torch.tensor(a, dtype=D), torch.tensor(b, dtype=D)
    assert torch.allclose(sgf.quat_to_matrix(sgf.quat_multiply(a, b)),
                          sgf.quat_to_matrix(a) @ sgf.quat_to_matrix(b), atol=1e-12)


@settings(deadline=None)
@given(e=st.tuples(st.floats(-179.9, 179.9), st.floats(-89.0, 89.0), st.floats(-179.9, 179.9)))
def test_euler_convention_and_round_trip(e):
    q = sgf.euler_to_quat(torch.tensor(e, dtype=D))
    assert torch.allclose(sgf.quat_to_matrix(q), euler_matrix(e), atol=1e-12)
    back = sgf.quat_to_euler(q)
    assert torch.allclose(back, torch.tensor(e, dtype=D), atol=1e-7)


@settings(deadline=None)
@given(q=quaternions)
def test_quat_euler_round_trip(q):
    q = torch.tensor(q, dtype=D)
    e = sgf.quat_to_euler(q)
    assert (e.abs() <= 180 + 1e-9).all()
    assert same_rotation(sgf.euler_to_quat(e), q, tol=1e-7)


# ----------------------------------------------------------------------------------------------
# PerAct's rotation bins
# ----------------------------------------------------------------------------------------------

def wrap_deg(a):
    return (a + 180.0) % 360.0 - 180.0


@settings(deadline=None)
@given(e=st.tuples(st.floats(-180, 180), st.floats(-85.0, 85.0), st.floats(-180, 180)))
def test_rotation_bins_round_trip_per_euler_axis(e):
    R = euler_matrix(e)
    q = train.matrix_to_quat(R)
    bins = sgf.discretize_rotation(q, 72)
    assert bins.dtype == torch.long and bins.shape == (3,)
    assert ((bins >= 0) & (bins < 72)).all()
    centre = bins.to(D) * 5.0 - 180.0
    err = wrap_deg(centre - torch.tensor(e, dtype=D)).abs()
    assert (err <= 2.5 + 1e-6).all(), (e, bins.tolist())
    back = sgf.undiscretize_rotation(bins, 72, dtype=D)
    assert geodesic_deg(sgf.quat_to_matrix(back), R) <= 7.5 + 1e-6


@settings(deadline=None)
@given(q=quaternions, n_bins=st.sampled_from([72, 36, 8]))
def test_rotation_bins_round_trip_geodesic(q, n_bins):
    """Any rotation, gimbal lock included: each of three Euler angles moves at most half a bin,
    so the rotation moves at most 1.5 bins (the geodesic metric is bi-invariant)."""
    q = torch.tensor(q, dtype=D)
    bins = sgf.discretize_rotation(q, n_bins)
    assert ((bins >= 0) & (bins < n_bins)).all()
    back = sgf.undiscretize_rotation(bins, n_bins, dtype=D)
    assert geodesic_deg(sgf.quat_to_matrix(back), sgf.quat_to_matrix(q)) <= 1.5 * 360 / n_bins + 1e-6


@pytest.mark.parametrize("n_bins", [72, 36])
def test_rotation_bins_are_exact_at_bin_centres(n_bins):
    bins = torch.tensor([[0, 36, 71], [10, 20, 30], [36, 18, 54]]) * n_bins // 72  # pitch (axis y) 0, -80, -90
    assert torch.equal(sgf.discretize_rotation(sgf.undiscretize_rotation(bins, n_bins, dtype=D), n_bins), bins)


# ----------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------

def test_camera_keyword_construction():
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    T = torch.eye(4)
    cam = sgf.Camera(K=K, world_to_camera=T, width=64, height=48)
    assert cam.width == 64 and cam.height == 48
    assert torch.equal(cam.K, K) and torch.equal(cam.world_to_camera, T)
    assert torch.allclose(cam.camera_to_world, torch.eye(4))
    cam64 = cam.to(dtype=D)
    assert cam64.K.dtype == D and cam64.world_to_camera.dtype == D and cam64.width == 64


@pytest.mark.parametrize("kwargs,name", [
    (dict(K=torch.eye(4)), "K"),
    (dict(K=torch.eye(3)[:2]), "K"),
    (dict(world_to_camera=torch.eye(3)), "world_to_camera"),
    (dict(world_to_camera=torch.eye(4)[:3]), "world_to_camera"),
    (dict(K=torch.full((3, 3), float("nan"))), "K"),
    (dict(world_to_camera=torch.full((4, 4), float("inf"))), "world_to_camera"),
    (dict(width=0), "width"),
    (dict(height=-3), "height"),
])
def test_camera_bad_input(kwargs, name):
    args = dict(K=torch.eye(3), world_to_camera=torch.eye(4), width=8, height=8)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        sgf.Camera(**args)


def project(points: torch.Tensor, cam) -> torch.Tensor:
    """[N,3] world -> [N,3] (u, v, z), written out with pixel centres at (c+.5, r+.5)."""
    T, K = cam.world_to_camera.to(D), cam.K.to(D)
    p = points @ T[:3, :3].T + T[:3, 3]
    return torch.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2],
                        K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2], p[:, 2]], 1)


def test_look_at():
    eye, target = (0.3, -0.5, 0.7), (0.05, 0.1, 0.0)
    cam = synthetic.look_at(eye, target, fov_deg=50.0, width=33, height=21, dtype=D)
    T = cam.world_to_camera
    assert torch.allclose(T[:3, :3] @ T[:3, :3].T, torch.eye(3, dtype=D), atol=1e-12)
    assert torch.linalg.det(T[:3, :3]).item() == pytest.approx(1.0)
    uvz = project(torch.tensor([target], dtype=D), cam)[0]
    assert uvz[:2].tolist() == pytest.approx([33 / 2, 21 / 2])  # the image centre
    assert uvz[2].item() == pytest.approx(float(np.linalg.norm(np.subtract(target, eye))))
    above = project(torch.tensor([[target[0], target[1], target[2] + 0.05]], dtype=D), cam)[0]
    assert above[1] < uvz[1]  # world up is image up (OpenCV y points down)
    edge = math.tan(math.radians(25)) * uvz[2].item()  # half the vertical field of view
    assert cam.K[1, 1].item() * edge / uvz[2].item() == pytest.approx(21 / 2)


def test_depth_to_points_matches_per_pixel_unprojection():
    rng = np.random.default_rng(0)
    cam = synthetic.look_at((0.4, -0.3, 0.5), (0, 0, 0), width=7, height=5, dtype=D)
    depth = torch.from_numpy(rng.uniform(0.2, 2.0, (5, 7)))
    pts = sgf.depth_to_points(depth, cam)
    assert pts.shape == (35, 3)
    K, Tinv = cam.K.numpy(), np.linalg.inv(cam.world_to_camera.numpy())
    for r in range(5):
        for c in range(7):
            z = depth[r, c].item()
            p_cam = np.array([(c + 0.5 - K[0, 2]) / K[0, 0] * z, (r + 0.5 - K[1, 2]) / K[1, 1] * z, z, 1])
            assert np.allclose(pts[r * 7 + c].numpy(), (Tinv @ p_cam)[:3], atol=1e-12)
    uvz = project(pts, cam)  # and projecting back lands on the pixel centres
    rr, cc = np.meshgrid(np.arange(5), np.arange(7), indexing="ij")
    assert np.allclose(uvz[:, 0].numpy(), cc.reshape(-1) + 0.5)
    assert np.allclose(uvz[:, 1].numpy(), rr.reshape(-1) + 0.5)


def test_depth_to_points_bad_shape():
    cam = synthetic.look_at((0.4, -0.3, 0.5), (0, 0, 0), width=7, height=5)
    with pytest.raises(ValueError, match="depth"):
        sgf.depth_to_points(torch.ones(7, 5), cam)


# ----------------------------------------------------------------------------------------------
# Cameras: tasks.camera_from_pybullet against PyBullet's own renderer
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pybullet_points():
    shot = oracles.pybullet_tabletop(64, 64)
    cam = tasks.camera_from_pybullet(shot["view"], shot["projection"], 64, 64, dtype=D)
    depth = tasks.pybullet_depth_to_metric(torch.from_numpy(shot["depth_buffer"]).to(D),
                                         shot["projection"])
    return sgf.depth_to_points(depth, cam).numpy(), shot["segmentation"].reshape(-1), cam, shot


def box_distance(p, centre, half):
    """Unsigned distance from points [N,3] to the surface of an axis-aligned box."""
    q = np.abs(p - np.asarray(centre)) - np.asarray(half)
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return np.abs(outside + inside)


def test_from_pybullet_table_and_box_tops_at_true_height(pybullet_points):
    pts, seg, _, _ = pybullet_points
    table = pts[seg == 0]
    assert len(table) > 3000
    assert np.abs(table[:, 2]).max() < 1e-3
    for k, (centre, half, _) in enumerate(oracles.TABLETOP_BOXES):
        mine = pts[seg == k + 1]
        top = mine[(np.abs(mine[:, 0] - centre[0]) < half[0] - 0.005)
                   & (np.abs(mine[:, 1] - centre[1]) < half[1] - 0.005)
                   & (mine[:, 2] > centre[2])]
        assert len(top) >= 3, k
        assert np.abs(top[:, 2] - (centre[2] + half[2])).max() < 1e-3, k


def test_from_pybullet_box_points_on_box_surfaces(pybullet_points):
    pts, seg, _, _ = pybullet_points
    for k, (centre, half, _) in enumerate(oracles.TABLETOP_BOXES):
        mine = pts[seg == k + 1]
        assert len(mine) > 10
        assert box_distance(mine, centre, half).max() < 4e-3, k


def test_from_pybullet_projects_box_corners_like_pybullet(pybullet_points):
    """A box's top corner, projected with the camera, lands where PyBullet drew the box."""
    _, seg, cam, _ = pybullet_points
    seg = seg.reshape(64, 64)
    centre, half, _ = oracles.TABLETOP_BOXES[0]
    top_centre = torch.tensor([[centre[0], centre[1], centre[2] + half[2]]], dtype=D)
    u, v, _ = project(top_centre, cam)[0].tolist()
    assert seg[int(v), int(u)] == 1


def test_pybullet_depth_to_metric_known_values():
    import pybullet as p
    near, far = 0.1, 4.0
    proj = p.computeProjectionMatrixFOV(60, 1.0, near, far)
    z = torch.tensor([near, 0.5, 1.0, far], dtype=D)
    buf = far * (z - near) / (z * (far - near))  # the OpenGL depth buffer, mapped to [0, 1]
    assert torch.allclose(tasks.pybullet_depth_to_metric(buf, proj), z, rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# Voxel grid
# ----------------------------------------------------------------------------------------------

BOUNDS = ((-0.3, -0.5, 0.0), (0.5, 0.3, 0.6))


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(0, 60), R=st.integers(2, 6))
def test_voxelize_matches_loop_oracle(seed, n, R):
    rng = np.random.default_rng(seed)
    lo, hi = np.array(BOUNDS[0]), np.array(BOUNDS[1])
    pts = rng.uniform(lo - 0.2, hi + 0.2, (n, 3))  # some outside the bounds
    k = rng.integers(3)  # and a few exactly on the box faces (min kept, max dropped)
    pts[: n // 4, k] = lo[k] if rng.random() < 0.5 else hi[k]
    cols = rng.uniform(0, 1, (n, 3))
    grid = sgf.voxelize(torch.from_numpy(pts), torch.from_numpy(cols), BOUNDS, R)
    assert grid.shape == (10, R, R, R) and grid.dtype == D
    ref = oracles.voxelize_loop(torch.from_numpy(pts), torch.from_numpy(cols), BOUNDS, R)
    assert torch.allclose(grid, ref, atol=1e-12)


def test_voxelize_channels_by_hand():
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.9, 0.1, 0.6], [1.0, 0.5, 0.5],
                        [-0.01, 0.5, 0.5]], dtype=D)
    cols = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, 1, 1]], dtype=D)
    grid = sgf.voxelize(pts, cols, ((0, 0, 0), (1, 1, 1)), 2)
    assert grid[9].sum() == 2  # the last two points are outside [0, 1)
    assert grid[9, 0, 0, 0] == 1 and grid[9, 1, 0, 1] == 1
    assert grid[0:3, 0, 0, 0].tolist() == pytest.approx([0.15, 0.15, 0.15])
    assert grid[3:6, 0, 0, 0].tolist() == pytest.approx([0.5, 0.5, 0.0])
    assert grid[0:6, 1, 0, 1].tolist() == pytest.approx([0.9, 0.1, 0.6, 0, 0, 1])
    assert grid[6:9, 1, 0, 1].tolist() == [1.0, 0.0, 1.0]
    assert grid[6:9, 0, 1, 1].tolist() == [0.0, 1.0, 1.0]  # index channels on empty voxels too
    assert (grid[0:6, 1, 1, 1] == 0).all()


def test_points_outside_bounds_are_ignored():
    rng = np.random.default_rng(1)
    inside = torch.from_numpy(rng.uniform(BOUNDS[0], BOUNDS[1], (40, 3)))
    outside = torch.from_numpy(rng.uniform(1.0, 2.0, (30, 3)) * rng.choice([-1, 1], (30, 3)))
    cols_in, cols_out = torch.rand(40, 3, dtype=D), torch.rand(30, 3, dtype=D)
    a = sgf.voxelize(inside, cols_in, BOUNDS, 8)
    b = sgf.voxelize(torch.cat([inside, outside]), torch.cat([cols_in, cols_out]), BOUNDS, 8)
    assert torch.equal(a, b)
    assert sgf.in_bounds(outside, BOUNDS).sum() == 0 and sgf.in_bounds(inside, BOUNDS).all()


def test_in_bounds_min_inclusive_max_exclusive():
    b = ((0, 0, 0), (1, 2, 3))
    pts = torch.tensor([[0, 0, 0], [1, 1, 1], [0.5, 2, 1], [0.5, 1.999, 2.999], [-1e-9, 1, 1]], dtype=D)
    assert sgf.in_bounds(pts, b).tolist() == [True, False, False, True, False]


def test_voxelize_empty_cloud_is_an_empty_grid():
    grid = sgf.voxelize(torch.zeros(0, 3, dtype=D), torch.zeros(0, 3, dtype=D), BOUNDS, 4)
    assert torch.allclose(grid, oracles.voxelize_loop(torch.zeros(0, 3), torch.zeros(0, 3), BOUNDS, 4))
    assert grid[9].sum() == 0


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), R=st.integers(1, 100))
def test_voxel_index_point_round_trip(seed, R):
    rng = np.random.default_rng(seed)
    lo, hi = np.array(BOUNDS[0]), np.array(BOUNDS[1])
    pts = torch.from_numpy(rng.uniform(lo, hi, (50, 3)))
    idx = sgf.point_to_voxel(pts, BOUNDS, R)
    assert idx.dtype == torch.long and ((idx >= 0) & (idx < R)).all()
    centres = sgf.voxel_to_point(idx, BOUNDS, R, dtype=D)
    half = torch.from_numpy((hi - lo) / R / 2)
    assert ((centres - pts).abs() <= half + 1e-12).all()
    assert torch.equal(sgf.point_to_voxel(centres, BOUNDS, R), idx)


@pytest.mark.parametrize("args,name", [
    (dict(points=torch.zeros(5, 2)), "points"),
    (dict(points=torch.zeros(5, 3, 1)), "points"),
    (dict(colors=torch.zeros(4, 3)), "colors"),
    (dict(colors=torch.zeros(5, 4)), "colors"),
    (dict(points=torch.tensor([[float("nan"), 0, 0]] * 5)), "points"),
    (dict(colors=torch.tensor([[0, float("inf"), 0]] * 5)), "colors"),
    (dict(bounds=((0, 0, 0), (1, 1))), "bounds"),
    (dict(bounds=(0, 0, 0, 1, 1)), "bounds"),
    (dict(bounds=((0, 0, 0), (1, 0, 1))), "bounds"),
    (dict(bounds=((0, 0, 0), (1, -1, 1))), "bounds"),
    (dict(resolution=0), "resolution"),
])
def test_voxelize_bad_input(args, name):
    call = dict(points=torch.rand(5, 3), colors=torch.rand(5, 3), bounds=((0, 0, 0), (1, 1, 1)),
                resolution=4)
    call.update(args)
    with pytest.raises(ValueError, match=name):
        sgf.voxelize(**call)


UNIT = ((0, 0, 0), (1, 1, 1))
CLOUD = torch.rand(5, 3, generator=torch.Generator().manual_seed(0))  # float32
CAM8 = synthetic.look_at((1.0, 0.0, 0.8), (0.45, 0.0, 0.0), width=8, height=8)  # float32


@pytest.mark.parametrize("call,name", [
    (lambda: sgf.voxelize(CLOUD, CLOUD.double(), UNIT, 4), "colors"),  # float64 colours, float32 points
    (lambda: sgf.voxelize(CLOUD.long(), CLOUD.long(), UNIT, 4), "points"),  # an integer cloud
    (lambda: sgf.voxelize(CLOUD, CLOUD, UNIT, 2.7), "resolution"),  # was silently 2
    (lambda: sgf.voxelize(CLOUD, CLOUD, UNIT, "4"), "resolution"),
    (lambda: sgf.voxelize(CLOUD, CLOUD, UNIT, True), "resolution"),
    (lambda: sgf.point_to_voxel(CLOUD, UNIT, 2.7), "resolution"),
    (lambda: sgf.point_to_voxel(CLOUD.long(), UNIT, 4), "points"),  # the bounds would round to integers
    (lambda: sgf.point_to_voxel(CLOUD[:, :2], UNIT, 4), "points"),
    (lambda: sgf.voxel_to_point(torch.zeros(5, 3, dtype=torch.long), UNIT, 2.7), "resolution"),
    (lambda: sgf.voxel_to_point(CLOUD, UNIT, 4), "index"),  # points where indices belong
    (lambda: sgf.in_bounds(CLOUD.long(), UNIT), "points"),
    (lambda: sgf.depth_to_points(torch.ones(8, 8), None), "camera"),
    (lambda: sgf.depth_to_points(torch.ones(8, 8, dtype=torch.long), CAM8), "depth"),
    (lambda: sgf.transform_points(torch.eye(4, dtype=D), CLOUD), "T"),
    (lambda: sgf.transform_points(torch.eye(4), CLOUD.long()), "points"),
    (lambda: sgf.project_gaussians(CLOUD, torch.eye(3).expand(5, 3, 3), None), "camera"),
    (lambda: sgf.project_gaussians(CLOUD, torch.eye(3, dtype=D).expand(5, 3, 3), CAM8), "Sigma"),
    (lambda: sgf.Camera(K=torch.eye(3, dtype=torch.long), world_to_camera=torch.eye(4), width=8, height=8), "K"),
    (lambda: sgf.Camera(K=torch.eye(3), world_to_camera=torch.eye(4, dtype=D), width=8, height=8), "world_to_camera"),
])
def test_bad_clouds_cameras_and_resolutions_are_refused_by_name(call, name):
    with pytest.raises(ValueError, match=rf"^{name}\b"):  # the message opens with the argument's name
        call()


def test_front_cloud_works_in_float32_whatever_the_inputs_dtype():
    depth = np.full((8, 8), 0.9)  # float64, as is the aug below
    rgb = np.zeros((8, 8, 3), np.uint8)
    args = (depth, rgb, CAM8.K.double().numpy(), CAM8.world_to_camera.double().numpy(), ((-5,) * 3, (5,) * 3))
    p64, c64, keep64 = train.front_cloud(*args, torch.eye(4, dtype=D))
    p32, c32, keep32 = train.front_cloud(*args, torch.eye(4))
    assert p64.dtype == torch.float32 and torch.equal(p64, p32) and torch.equal(keep64, keep32)


@pytest.mark.parametrize("fn", [sgf.in_bounds, lambda p, b: sgf.point_to_voxel(p, b, 4)])
def test_bounds_checked_everywhere(fn):
    with pytest.raises(ValueError, match="bounds"):
        fn(torch.rand(5, 3), ((0, 0, 0), (0, 1, 1)))
