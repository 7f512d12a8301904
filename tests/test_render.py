"""sgf.render_gaussians against the per-pixel loop oracle, gradients, properties and PyBullet."""
import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings, strategies as st

import oracles
import sgf
import synthetic
import tasks

OUTPUTS = ("rgb", "coverage", "depth", "features")


# ----------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------

def random_rotation(rng) -> np.ndarray:
    return oracles.quat_to_matrix_np(rng.normal(size=4))


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def random_scene(seed, n, H, W, C=3, F=0, behind=True, capped=True, dtype=torch.float64):
    """A random camera and n Gaussians: most in front and near the image, some off-image (a few
    far enough that the frustum clamp in J is active), some close to or behind the camera.

    Opacities stay in [0.02, 0.98] except for at most one Gaussian above 0.99 (two Gaussians
    both capped at 0.99 leave T = 0.01^2, exactly on the 1e-4 stop threshold, where either
    reading of the rule is right)."""
    rng = np.random.default_rng(seed)
    fx = rng.uniform(0.8, 1.6) * W
    fy = fx * rng.uniform(0.9, 1.1)
    cx, cy = W / 2 + rng.uniform(-1, 1), H / 2 + rng.uniform(-1, 1)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    world_to_camera = rigid(random_rotation(rng), rng.normal(size=3))
    z = rng.uniform(0.3, 3.0, n)
    kind = rng.random(n)
    if behind:
        z = np.where(kind < 0.12, rng.uniform(-1.0, 0.01, n), z)  # behind / too near: dropped
        z = np.where((kind >= 0.12) & (kind < 0.2), rng.uniform(0.02, 0.2, n), z)  # very near
    u = rng.uniform(-0.5 * W, 1.5 * W, n)
    v = rng.uniform(-0.5 * H, 1.5 * H, n)
    centre = rng.random(n) < 0.4  # keep a good share on the image
    u = np.where(centre, rng.uniform(0.3 * W, 0.7 * W, n), u)
    v = np.where(centre, rng.uniform(0.3 * H, 0.7 * H, n), v)
    sigma_px = np.exp(rng.uniform(np.log(0.3), np.log(5.0), (n, 3)))
    quats = rng.normal(size=(n, 4)) * rng.uniform(0.5, 2.0, (n, 1))
    opacities = rng.uniform(0.02, 0.98, n)
    # a stack of opaque, wide Gaussians on one spot: enough of them take T below 1e-4 there
    stack = (rng.random(n) < 0.35) & (z > 0.3)
    u0, v0 = rng.uniform(0.2 * W, 0.8 * W), rng.uniform(0.2 * H, 0.8 * H)
    u = np.where(stack, u0 + rng.uniform(-1, 1, n), u)
    v = np.where(stack, v0 + rng.uniform(-1, 1, n), v)
    sigma_px = np.where(stack[:, None], rng.uniform(2.0, 4.0, (n, 3)), sigma_px)
    opacities = np.where(stack, rng.uniform(0.85, 0.98, n), opacities)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)
    means = (cam - world_to_camera[:3, 3]) @ world_to_camera[:3, :3]  # camera -> world
    scales = sigma_px * np.abs(z)[:, None] / fx
    if capped and rng.random() < 0.5:
        opacities[rng.integers(n)] = rng.uniform(0.991, 1.0)
    colors = rng.uniform(0, 1, (n, C))
    features = rng.normal(size=(n, F)) if F > 0 else None
    t = lambda a: torch.tensor(a, dtype=dtype)
    camera = sgf.Camera(K=t(K), world_to_camera=t(world_to_camera), width=W, height=H)
    scene = dict(means=t(means), quats=t(quats), scales=t(scales), opacities=t(opacities),
                 colors=t(colors), camera=camera, features=None if features is None else t(features))
    return scene


def render(scene, renderer=None):
    return (renderer or sgf.render_gaussians)(**scene)


def assert_close(out, ref, tol, keys=OUTPUTS):
    for k in keys:
        if k not in ref:
            assert k not in out
            continue
        assert out[k].shape == ref[k].shape, k
        err = (out[k].to(torch.float64) - ref[k].to(torch.float64)).abs().max().item()
        assert err <= tol, f"{k}: max abs error {err:.3g} > {tol}"


scenes = dict(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 25), H=st.integers(8, 16),
              W=st.integers(8, 16), C=st.integers(1, 4), F=st.integers(0, 3))


# ----------------------------------------------------------------------------------------------
# Against the oracles
# ----------------------------------------------------------------------------------------------

@settings(deadline=None)
@given(**scenes)
@example(seed=0, n=25, H=16, W=16, C=4, F=3)  # the largest scene
def test_matches_loop_oracle(seed, n, H, W, C, F):
    scene = random_scene(seed, n, H, W, C, F)
    out = render(scene)
    assert out["rgb"].shape == (H, W, C) and out["coverage"].shape == (H, W)
    assert out["depth"].shape == (H, W) and out["rgb"].dtype == torch.float64
    assert ("features" in out) == (F > 0)
    assert_close(out, oracles.render_loop(**scene), 1e-6)


def test_frustum_clamp_off_image():
    """A wide Gaussian whose mean lies beyond 1.3 x the half field of view still reaches the
    image; its footprint uses the clamped J."""
    H = W = 9
    K = torch.tensor([[9.0, 0, 4.5], [0, 9.0, 4.5], [0, 0, 1]], dtype=torch.float64)
    cam = sgf.Camera(K=K, world_to_camera=torch.eye(4, dtype=torch.float64), width=W, height=H)
    z = 1.0
    u = 4.5 + 1.6 * W / 2  # x/z = 0.8 > lim 1.3 * W / (2 fx) = 0.65
    scene = dict(means=torch.tensor([[(u - 4.5) / 9.0 * z, 0.0, z]], dtype=torch.float64),
                 quats=torch.tensor([[1.0, 0.2, -0.3, 0.1]], dtype=torch.float64),
                 scales=torch.tensor([[0.5, 0.3, 0.4]], dtype=torch.float64),
                 opacities=torch.tensor([0.9], dtype=torch.float64),
                 colors=torch.tensor([[1.0, 0.5, 0.25]], dtype=torch.float64), camera=cam)
    ref = oracles.render_loop(**scene)
    assert ref["coverage"].max() > 0.05  # it does reach the image
    assert_close(render(scene), ref, 1e-6)


# ----------------------------------------------------------------------------------------------
# The 3DGS rules, on hand-computed cases
# ----------------------------------------------------------------------------------------------

def axis_camera(size=9, f=10.0, dtype=torch.float64):
    """Identity pose, odd image, principal point at the centre of the middle pixel."""
    c = size / 2  # centre of pixel (size // 2) is at size // 2 + 0.5 = size / 2
    K = torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1]], dtype=dtype)
    return sgf.Camera(K=K, world_to_camera=torch.eye(4, dtype=dtype), width=size, height=size)


def on_axis(zs, opacities, colors, scale=0.05, dtype=torch.float64):
    n = len(zs)
    return dict(means=torch.tensor([[0.0, 0.0, z] for z in zs], dtype=dtype),
                quats=torch.tensor([[1.0, 0, 0, 0]] * n, dtype=dtype),
                scales=torch.full((n, 3), scale, dtype=dtype),
                opacities=torch.tensor(opacities, dtype=dtype),
                colors=torch.tensor(colors, dtype=dtype), camera=axis_camera(dtype=dtype))


@settings(deadline=None)
@given(o=st.floats(0.01, 1.0), z=st.floats(0.2, 5.0), scale=st.floats(0.001, 0.5))
def test_single_gaussian_on_axis_is_the_closed_form_2d_gaussian(o, z, scale):
    """A round Gaussian of standard deviation `scale` at depth z on the axis of a camera of focal
    length f projects to variance (f scale / z)^2 + the EWA low-pass in px^2 around the middle
    pixel's centre; every pixel's weight is o exp(-r^2 / 2 var), capped at 0.99 and skipped below
    1/255, at r px from it."""
    scene = on_axis([z], [o], [[0.2, 0.6, 1.0]], scale=scale)
    out = render(scene)
    f = scene["camera"].K[0, 0].item()
    var = (f * scale / z) ** 2 + oracles.EWA_LOWPASS  # px^2
    r, c = np.meshgrid(np.arange(9) - 4.0, np.arange(9) - 4.0, indexing="ij")  # from the middle pixel
    raw = o * np.exp(-(r * r + c * c) / (2 * var))
    w = np.where(raw >= oracles.MIN_OMEGA, np.minimum(oracles.MAX_OMEGA, raw), 0.0)
    clear = np.abs(raw - oracles.MIN_OMEGA) > 1e-9  # on the 1/255 edge either reading is right
    np.testing.assert_allclose(out["coverage"].numpy()[clear], w[clear], rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["depth"].numpy()[clear], z * w[clear], rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["rgb"].numpy()[clear], w[clear][:, None] * np.array([0.2, 0.6, 1.0]),
                               rtol=0, atol=1e-9)


def test_stop_rule_drops_the_gaussian_that_would_go_below_1e4():
    # T after two 0.98s is 4e-4; the third would take it to 8e-6 < 1e-4, so it and the fourth
    # are not added.
    scene = on_axis([1.0, 2.0, 3.0, 4.0], [0.98, 0.98, 0.98, 0.5],
                    [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    out = render(scene)
    m = 4
    assert out["coverage"][m, m].item() == pytest.approx(0.98 + 0.02 * 0.98, abs=1e-12)
    assert out["depth"][m, m].item() == pytest.approx(1.0 * 0.98 + 2.0 * 0.02 * 0.98, abs=1e-12)
    assert torch.allclose(out["rgb"][m, m], torch.tensor([0.98, 0.0196, 0.0], dtype=torch.float64),
                          atol=1e-12)


def test_omega_below_1_255_is_skipped_and_does_not_attenuate():
    scene = on_axis([1.0, 2.0], [0.003, 0.5], [[1, 0, 0], [0, 1, 0]])
    out = render(scene)
    m = 4
    assert out["coverage"][m, m].item() == pytest.approx(0.5, abs=1e-12)
    assert out["rgb"][m, m].tolist() == pytest.approx([0.0, 0.5, 0.0], abs=1e-12)


def test_omega_capped_at_099():
    out = render(on_axis([1.0, 2.0], [1.0, 1.0], [[1, 0, 0], [0, 0, 1]]))
    m = 4
    # the second 0.99 would leave T = 0.01 * 0.01 = 1e-4 (+ rounding): only assert the first
    assert out["rgb"][m, m, 0].item() == pytest.approx(0.99, abs=1e-12)


def test_sorted_by_depth_not_input_order():
    out = render(on_axis([2.0, 1.0], [0.5, 0.5], [[1, 0, 0], [0, 1, 0]]))
    m = 4
    assert out["rgb"][m, m].tolist() == pytest.approx([0.25, 0.5, 0.0], abs=1e-12)


# ----------------------------------------------------------------------------------------------
# Properties
# ----------------------------------------------------------------------------------------------

@settings(deadline=None)
@given(**scenes, perm_seed=st.integers(0, 2 ** 32 - 1))
def test_invariant_to_gaussian_order(seed, n, H, W, C, F, perm_seed):
    scene = random_scene(seed, n, H, W, C, F)
    perm = torch.from_numpy(np.random.default_rng(perm_seed).permutation(n))
    shuffled = dict(scene, **{k: scene[k][perm] for k in
                              ("means", "quats", "scales", "opacities", "colors")})
    if scene["features"] is not None:
        shuffled["features"] = scene["features"][perm]
    assert_close(render(shuffled), render(scene), 1e-12)


@settings(deadline=None)
@given(**scenes)
def test_coverage_in_unit_interval_and_colours_bounded(seed, n, H, W, C, F):
    out = render(random_scene(seed, n, H, W, C, F))
    assert out["coverage"].min() >= 0 and out["coverage"].max() <= 1
    # colours lie in [0, 1]: a blend with total weight (coverage) c stays in [0, c]
    assert (out["rgb"] >= -1e-12).all() and (out["rgb"] <= out["coverage"][..., None] + 1e-12).all()


def camera_z(scene):
    T = scene["camera"].world_to_camera
    return (scene["means"] @ T[:3, :3].T + T[:3, 3])[:, 2]


def subset(scene, idx):
    out = dict(scene, **{k: scene[k][idx] for k in ("means", "quats", "scales", "opacities", "colors")})
    if scene["features"] is not None:
        out["features"] = scene["features"][idx]
    return out


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 12), H=st.integers(8, 12),
       W=st.integers(8, 12))
def test_transmittance_never_increases(seed, n, H, W):
    """Adding Gaussians front to back (each behind all before it) never lowers the coverage 1 - T."""
    scene = random_scene(seed, n, H, W, behind=False)
    order = torch.argsort(camera_z(scene))
    previous = torch.zeros(H, W, dtype=torch.float64)
    for k in range(1, n + 1):
        coverage = render(subset(scene, order[:k]))["coverage"]
        assert (coverage >= previous - 1e-12).all()
        previous = coverage


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 25), m=st.integers(1, 5), C=st.integers(1, 4),
       F=st.integers(0, 3))
def test_zero_opacity_gaussians_change_no_bit_of_the_others_image(seed, n, m, C, F):
    """m wide Gaussians of opacity 0, one nearer the camera than every other Gaussian and the
    rest among them, with bright colours and features: the image of the other n is the same to
    the last bit (they take no place in any pixel's list, so nothing behind them moves), and
    alone they render black. Round Gaussians and an identity camera (pixel_scene), so that each
    Gaussian's projection has the same bits whatever is projected beside it: with a rotated
    camera the batched 2x2 matrix products round a row differently at another batch position
    (1e-15 apart in float64)."""
    rng = np.random.default_rng(seed)

    def gaussians(count, opacities, sigma_px, zs):
        scene = pixel_scene(np.stack([rng.integers(0, 32, count), rng.integers(0, 32, count)], 1), opacities,
                            sigma_px, zs)
        scene["colors"] = torch.from_numpy(rng.uniform(0, 1, (count, C)))
        scene["features"] = None if F == 0 else torch.from_numpy(rng.normal(size=(count, F)))
        return scene

    scene = gaussians(n, rng.uniform(0.05, 1.0, n), rng.uniform(0.3, 3.0, n), rng.uniform(0.5, 3.0, n))
    zeros = gaussians(m, np.zeros(m), rng.uniform(3.0, 8.0, m), np.append(0.1, rng.uniform(0.5, 3.0, m - 1)))
    zeros["quats"] = torch.from_numpy(rng.normal(size=(m, 4)))
    zeros["colors"] = torch.full((m, C), 5.0, dtype=torch.float64)
    zeros["features"] = None if F == 0 else torch.full((m, F), -7.0, dtype=torch.float64)
    assert_close(render(join(zeros, scene)), render(scene), 0.0)
    alone = render(zeros)
    for k in OUTPUTS:
        if k in alone:
            assert (alone[k] == 0).all(), k


@settings(deadline=None)
@given(**scenes, g_seed=st.integers(0, 2 ** 32 - 1))
def test_rigid_motion_of_camera_and_scene_changes_nothing(seed, n, H, W, C, F, g_seed):
    scene = random_scene(seed, n, H, W, C, F)
    rng = np.random.default_rng(g_seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(-2.5, 2.5)  # |angle| < pi keeps the trace of Q healthy
    q = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
    Q = oracles.quat_to_matrix_np(q)
    G = rigid(Q, rng.normal(size=3))
    moved = dict(scene)
    moved["means"] = torch.from_numpy(scene["means"].numpy() @ Q.T + G[:3, 3])
    moved["quats"] = torch.from_numpy(oracles.hamilton_np(q, scene["quats"].numpy()))
    cam = scene["camera"]
    moved["camera"] = sgf.Camera(K=cam.K, world_to_camera=cam.world_to_camera @ torch.from_numpy(
        np.linalg.inv(G)), width=cam.width, height=cam.height)
    assert_close(render(moved), render(scene), 1e-9)


@settings(deadline=None)
@given(**scenes, z_behind=st.lists(st.sampled_from([0.0099, 0.005, 0.0, -0.01, -0.5, -3.0]),
                                     min_size=1, max_size=5))
def test_gaussians_behind_the_camera_contribute_nothing(seed, n, H, W, C, F, z_behind):
    scene = random_scene(seed, n, H, W, C, F, behind=False)
    Tcw = scene["camera"].world_to_camera
    m = len(z_behind)
    # wide, opaque, and right in front of (or behind) the lens: they would cover the image
    cam_pts = torch.tensor([[0.01 * i, -0.01 * i, z] for i, z in enumerate(z_behind)],
                           dtype=torch.float64)
    world = (cam_pts - Tcw[:3, 3]) @ Tcw[:3, :3]
    extra = dict(means=world, quats=torch.tensor([[1.0, 0, 0, 0]] * m, dtype=torch.float64),
                 scales=torch.full((m, 3), 0.5, dtype=torch.float64),
                 opacities=torch.full((m,), 0.97, dtype=torch.float64),
                 colors=torch.ones(m, C, dtype=torch.float64),
                 features=None if F == 0 else torch.ones(m, F, dtype=torch.float64))
    both = {k: (scene[k] if k == "camera" or scene[k] is None else torch.cat([scene[k], extra[k]]))
            for k in scene}
    assert_close(render(both), render(scene), 0.0)


def pixel_scene(pixels, opacities, sigma_px, zs, size=32):
    """Gaussians centred on the given (row, col) pixel centres of an identity-pose camera, round
    with `sigma_px` px standard deviation; colour = one-hot of the Gaussian's index mod 3."""
    f = float(size)
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], dtype=torch.float64)
    camera = sgf.Camera(K=K, world_to_camera=torch.eye(4, dtype=torch.float64), width=size, height=size)
    rc = torch.tensor(pixels, dtype=torch.float64).reshape(-1, 2)
    z = torch.tensor(zs, dtype=torch.float64)
    n = z.shape[0]
    means = torch.stack([(rc[:, 1] + 0.5 - size / 2) / f * z, (rc[:, 0] + 0.5 - size / 2) / f * z, z], 1)
    return dict(means=means, quats=torch.tensor([[1.0, 0, 0, 0]] * n, dtype=torch.float64),
                scales=(torch.tensor(sigma_px, dtype=torch.float64) * z / f)[:, None].repeat(1, 3),
                opacities=torch.tensor(opacities, dtype=torch.float64),
                colors=torch.eye(3, dtype=torch.float64)[torch.arange(n) % 3], camera=camera,
                features=None)


def join(a, b):
    return {k: (a[k] if k == "camera" or a[k] is None else torch.cat([a[k], b[k]])) for k in a}


@settings(deadline=None, max_examples=10)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 160))
@example(seed=0, n=80)  # a running sum of log(1 - alpha) over the whole image dropped the second
@example(seed=1, n=40)  # Gaussian here (and changed the pixel's last bits for most n)
def test_far_gaussians_do_not_change_a_pixel(seed, n):
    """Two opacity-1 Gaussians on pixel (20, 20), both capped at 0.99, leave T = 0.01 * 0.01 =
    1.0000000000000018e-4 >= 1e-4 (float64), so the second one is blended. n faint Gaussians in
    rows 0-5 reach no further than row 8: pixel (20, 20) must not change, bit for bit."""
    pair = pixel_scene([(20, 20), (20, 20)], [1.0, 1.0], [0.8, 0.8], [1.0, 2.0])
    rng = np.random.default_rng(seed)
    faint = pixel_scene(np.stack([rng.integers(0, 6, n), rng.integers(0, 32, n)], 1),
                        rng.uniform(0.01, 0.3, n), rng.uniform(0.3, 0.8, n), rng.uniform(0.5, 3.0, n))
    alone, together = render(pair), render(join(pair, faint))
    for k in ("rgb", "coverage", "depth"):
        assert torch.equal(alone[k][20, 20], together[k][20, 20]), k
    # both Gaussians are blended, as in the per-pixel loop
    assert alone["rgb"][20, 20, 1].item() == pytest.approx(0.01 * 0.99, abs=1e-12)
    assert alone["coverage"][20, 20].item() == oracles.render_loop(**pair)["coverage"][20, 20].item()


@settings(deadline=None, max_examples=15)
@given(seed=st.integers(0, 2 ** 32 - 1), n_top=st.integers(1, 60), n_bottom=st.integers(1, 60))
def test_float32_pixels_see_only_their_own_gaussians(seed, n_top, n_bottom):
    """Per-pixel independence in float32: Gaussians centred in rows 0-5 reach no further than
    row 9, those in rows 26-31 no nearer than row 22 (sigma <= 0.8 px before the low-pass, at
    most 3.33 sigma); rendered together, each half of the image is the render of its own half's
    Gaussians alone, bit for bit (a running product or sum over all pairs, as once over log(1 -
    alpha), would carry one half's rounding into the other)."""
    rng = np.random.default_rng(seed)

    def gaussians(rows, count):
        scene = pixel_scene(np.stack([rng.integers(*rows, count), rng.integers(0, 32, count)], 1),
                            rng.uniform(0.05, 1.0, count), rng.uniform(0.3, 0.8, count), rng.uniform(0.5, 3.0, count))
        return dict(scene, camera=scene["camera"].to(dtype=torch.float32),
                    **{k: scene[k].to(torch.float32) for k in ("means", "quats", "scales", "opacities", "colors")})

    top, bottom = gaussians((0, 6), n_top), gaussians((26, 32), n_bottom)
    together, alone_top, alone_bottom = render(join(top, bottom)), render(top), render(bottom)
    for k in ("rgb", "coverage", "depth"):
        assert together[k].dtype == torch.float32
        assert torch.equal(together[k][:16], alone_top[k][:16]), k
        assert torch.equal(together[k][16:], alone_bottom[k][16:]), k
    assert (alone_top["coverage"][:10] > 0).any() and (alone_bottom["coverage"][22:] > 0).any()


def test_gaussian_exactly_at_near_plane_is_dropped():
    # identity camera: camera z is exactly 0.01 (dropped) or 0.0101 (kept)
    dropped = render(on_axis([0.01, 1.0], [0.9, 0.5], [[1, 0, 0], [0, 1, 0]], scale=0.001))
    assert dropped["rgb"][4, 4].tolist() == pytest.approx([0.0, 0.5, 0.0], abs=1e-12)
    kept = render(on_axis([0.0101, 1.0], [0.9, 0.5], [[1, 0, 0], [0, 1, 0]], scale=0.001))
    assert kept["rgb"][4, 4, 0].item() == pytest.approx(0.9, abs=1e-9)


# ----------------------------------------------------------------------------------------------
# Gradients and dtypes
# ----------------------------------------------------------------------------------------------

def gradcheck_scene():
    """Three wide Gaussians over a 6 x 6 image: every raw alpha is well inside (1/255, 0.99) and
    T stays far above 1e-4, so the renderer is smooth there."""
    scene = random_scene(3, 3, 6, 6, C=2, F=2, behind=False, capped=False)
    rng = np.random.default_rng(0)
    Tcw = scene["camera"].world_to_camera.numpy()
    fx = scene["camera"].K[0, 0].item()
    cx, cy = scene["camera"].K[0, 2].item(), scene["camera"].K[1, 2].item()
    z = np.array([1.0, 1.6, 2.3])
    u, v = rng.uniform(2, 4, 3), rng.uniform(2, 4, 3)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fx * z, z], 1)
    scene["means"] = torch.from_numpy((cam - Tcw[:3, 3]) @ Tcw[:3, :3])
    scene["scales"] = torch.from_numpy(rng.uniform(3.0, 5.0, (3, 3)) * z[:, None] / fx)
    scene["opacities"] = torch.tensor([0.6, 0.45, 0.7], dtype=torch.float64)
    for zi, i, u, v, S2 in oracles.project_gaussians_loop(scene["means"], scene["quats"],
                                                            scene["scales"], scene["camera"]):
        conic = np.linalg.inv(S2)
        for r in range(6):
            for c in range(6):
                d = np.array([c + 0.5 - u, r + 0.5 - v])
                a = scene["opacities"][i].item() * math.exp(-0.5 * d @ conic @ d)
                assert 3 / 255 < a < 0.95
    return scene


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "colors", "features"])
def test_gradcheck(name):
    scene = gradcheck_scene()

    def f(x):
        out = render(dict(scene, **{name: x}))
        return tuple(out[k] for k in OUTPUTS)

    x = scene[name].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-6, rtol=1e-4)
    # the gradient is not identically zero
    g, = torch.autograd.grad(sum(o.sum() for o in f(x)), x)
    assert g.abs().max() > 1e-3


def test_dense_gradient_matches():
    scene = gradcheck_scene()
    names = ["means", "quats", "scales", "opacities", "colors", "features"]
    grads = []
    for renderer in (sgf.render_gaussians, oracles.render_dense):
        xs = {k: scene[k].clone().requires_grad_(True) for k in names}
        out = renderer(**dict(scene, **xs))
        loss = sum((o * torch.linspace(-1, 1, o.numel(), dtype=o.dtype).reshape(o.shape)).sum()
                   for o in out.values())
        grads.append(torch.autograd.grad(loss, [xs[k] for k in names]))
    for name, a, b in zip(names, *grads):
        assert torch.allclose(a, b, atol=1e-9, rtol=1e-7), name


@pytest.mark.parametrize("seed", range(5))
def test_float32_agrees_with_float64(seed):
    scene = random_scene(seed, 20, 16, 16, C=3, F=2)
    out64 = render(scene)
    scene32 = {k: (v.to(torch.float32) if isinstance(v, torch.Tensor) else v) for k, v in scene.items()}
    scene32["camera"] = scene["camera"].to(dtype=torch.float32)
    out32 = render(scene32)
    for k in OUTPUTS:
        assert out32[k].dtype == torch.float32
    assert_close(out32, out64, 1e-4)
    # and float32 gradients exist
    means = scene32["means"].clone().requires_grad_(True)
    render(dict(scene32, means=means))["coverage"].sum().backward()
    assert means.grad is not None and means.grad.dtype == torch.float32


def tabletop_scene(seed, n, size, dtype=torch.float64):
    """n Gaussians on a 0.6 m table top and on the sides and tops of three random boxes (scales
    3-12 mm, opacities 0.5-1), seen from 0.8 m at about 45 degrees, as in bench_foundations.py."""
    rng = np.random.default_rng(seed)
    faces = [(np.array([-0.3, -0.3, 0.0]), np.array([0.6, 0, 0]), np.array([0, 0.6, 0]))]
    for _ in range(3):
        h = rng.uniform(0.02, 0.06, 3)  # half extents
        lo = np.append(rng.uniform(-0.2, 0.2, 2) - h[:2], 0.0)
        ex, ey, ez = np.diag(2 * h)
        faces += [(lo + ez, ex, ey), (lo, ex, ez), (lo + ey, ex, ez), (lo, ey, ez), (lo + ex, ey, ez)]
    area = np.array([np.linalg.norm(np.cross(a, b)) for _, a, b in faces])
    k = rng.choice(len(faces), n, p=area / area.sum())
    on_face = rng.random((n, 2))  # [n,2] place on the face, in edge lengths
    means = np.stack([faces[i][0] + s * faces[i][1] + t * faces[i][2] for i, (s, t) in zip(k, on_face)])
    d = 0.8 / math.sqrt(2)
    eye = np.array([0.0, -d, d]) + rng.uniform(-0.05, 0.05, 3)
    camera = synthetic.look_at(tuple(eye), (0.0, 0.0, 0.0), fov_deg=60.0, width=size, height=size,
                                dtype=dtype)
    t = lambda a: torch.tensor(a, dtype=dtype)
    return dict(means=t(means), quats=t(rng.normal(size=(n, 4))), scales=t(rng.uniform(0.003, 0.012, (n, 3))),
                opacities=t(rng.uniform(0.5, 1.0, n)), colors=t(rng.uniform(0, 1, (n, 3))), camera=camera,
                features=None)


def depth_rank(scene):
    """Each Gaussian's place in the renderer's front-to-back order (a stable sort of camera z)."""
    order = torch.argsort(camera_z(scene), stable=True)
    return torch.empty_like(order).scatter_(0, order, torch.arange(order.shape[0]))


@pytest.mark.parametrize("seed", [0, 1, 8])
def test_float32_agrees_with_float64_on_a_tabletop(seed):
    """64 x 64, 2048 Gaussians, ~50k overlapping pairs: float32 is within 1e-5 of float64.

    Gaussians whose depths differ by less than float32 resolves can be blended in the other
    order, which moves their pixels' colours by up to alpha in any float32 renderer (seeds 0
    and 8: two Gaussians 1e-8 m apart); those pixels are left out, and they are few."""
    scene = tabletop_scene(seed, 2048, 64)
    scene32 = dict(scene, camera=scene["camera"].to(dtype=torch.float32),
                   **{k: scene[k].to(torch.float32) for k in ("means", "quats", "scales", "opacities", "colors")})
    with torch.no_grad():
        out64, out32 = render(scene), render(scene32)
        reordered = torch.nonzero(depth_rank(scene) != depth_rank(scene32)).squeeze(1)
        left_out = render(subset(scene, reordered))["coverage"] > 0
    assert out64["coverage"].max() > 0.99  # the table covers the image
    assert left_out.sum() <= 64
    for k in ("rgb", "coverage"):
        err = (out32[k].double() - out64[k]).abs()
        err = err.amax(-1) if k == "rgb" else err
        assert err[~left_out].max() <= 1e-5, f"{k}: {err[~left_out].max():.3g}"


# ----------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------

def poke(x, i, value):
    """A copy of x with its i-th element (row-major) set to value."""
    x = x.clone()
    x.reshape(-1)[i] = value
    return x


def small_scene():
    return random_scene(1, 4, 8, 8, C=3, F=2, behind=False)


@pytest.mark.parametrize("name,bad", [
    ("means", lambda s: s["means"][:, :2]),
    ("quats", lambda s: s["quats"][:, :3]),
    ("quats", lambda s: s["quats"][:2]),
    ("scales", lambda s: s["scales"][:, :1]),
    ("scales", lambda s: s["scales"][1:]),
    ("opacities", lambda s: s["opacities"][:, None]),
    ("opacities", lambda s: s["opacities"][:3]),
    ("colors", lambda s: s["colors"][:2]),
    ("colors", lambda s: s["colors"][:, 0]),
    ("features", lambda s: s["features"][:3]),
    ("features", lambda s: s["features"][:, 0]),
    ("means", lambda s: poke(s["means"], 1, float("nan"))),
    ("quats", lambda s: poke(s["quats"], 0, float("nan"))),
    ("scales", lambda s: poke(s["scales"], 2, float("inf"))),
    ("opacities", lambda s: poke(s["opacities"], 0, float("nan"))),
    ("colors", lambda s: poke(s["colors"], 3, float("nan"))),
    ("features", lambda s: poke(s["features"], 0, float("nan"))),
    ("scales", lambda s: poke(s["scales"], 1, 0.0)),
    ("scales", lambda s: poke(s["scales"], 1, -0.1)),
    ("opacities", lambda s: poke(s["opacities"], 1, 1.5)),
    ("opacities", lambda s: poke(s["opacities"], 1, -0.01)),
    ("means", lambda s: s["means"].long()),  # an integer cloud
    ("quats", lambda s: s["quats"].float()),  # the scene is float64: one float32 argument among them
    ("scales", lambda s: s["scales"].float()),
    ("opacities", lambda s: s["opacities"].float()),
    ("colors", lambda s: s["colors"].float()),
    ("features", lambda s: s["features"].float()),
])
def test_bad_input_raises_naming_the_argument(name, bad):
    scene = small_scene()
    scene[name] = bad(scene)
    with pytest.raises(ValueError, match=name):
        render(scene)


def test_a_missing_camera_is_named():
    s = small_scene()
    with pytest.raises(ValueError, match="camera must be an sgf.Camera"):
        sgf.render_gaussians(s["means"], s["quats"], s["scales"], s["opacities"], s["colors"], None)


# ----------------------------------------------------------------------------------------------
# PyBullet cross-check: one Gaussian per unprojected pixel renders PyBullet's image back
# ----------------------------------------------------------------------------------------------

def test_pybullet_scene_renders_back():
    # ~70 degrees down from 0.85 m: on a steeper, nearer view each pixel's depth differs less
    # from its neighbours', whose splats overlap it (by design: the 0.3 px^2 low-pass alone
    # spreads a splat over ~0.55 px)
    shot = oracles.pybullet_tabletop(64, 64, eye=(0.0, -0.3, 0.8), target=(0.0, 0.0, 0.02))
    cam = tasks.camera_from_pybullet(shot["view"], shot["projection"], 64, 64, dtype=torch.float64)
    depth = tasks.pybullet_depth_to_metric(torch.from_numpy(shot["depth_buffer"]).to(torch.float64),
                                         shot["projection"])
    points = sgf.depth_to_points(depth, cam)  # [4096,3]
    z = depth.reshape(-1)
    n = points.shape[0]
    fx = cam.K[0, 0].item()
    colors = torch.from_numpy(shot["rgb"].reshape(-1, 3).astype(np.float64) / 255)
    out = sgf.render_gaussians(points, torch.tensor([[1.0, 0, 0, 0]] * n, dtype=torch.float64),
                               (0.5 * z / fx)[:, None].repeat(1, 3),  # half a pixel
                               torch.full((n,), 0.98, dtype=torch.float64), colors, cam)
    assert out["coverage"].min() > 0.99  # no holes: a half-pixel error in K leaves ~0.91 at the border
    depth_err = (out["depth"] / out["coverage"] - depth).abs()
    assert depth_err.median() < 0.005
    mse = ((out["rgb"] - colors.reshape(64, 64, 3)) ** 2).mean().item()
    psnr = 10 * math.log10(1.0 / mse)
    assert psnr >= 20.0, psnr
