"""sgf.chamfer_distance, Eq. (8), against the O(NM) loop and its properties; its grid search
against the brute-force scan on ordinary and awkward clouds."""
import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings, strategies as st

import oracles
import sgf

D = torch.float64


def cloud(seed, n, spread=1.0, dtype=D):
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.normal(size=(n, 3)) * spread).to(dtype)


clouds = dict(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 25), m=st.integers(1, 25))


@settings(deadline=None)
@given(**clouds)
def test_matches_loop_value_and_gradient(seed, n, m):
    x = cloud(seed, n).requires_grad_(True)
    y = (cloud(seed + 1, m, spread=0.7) + 0.3).requires_grad_(True)
    ours = sgf.chamfer_distance(x, y)
    ref = oracles.chamfer_loop(x, y)
    assert ours.shape == () and ours.dtype == D
    assert ours.item() == pytest.approx(ref.item(), rel=1e-12, abs=1e-14)
    gx, gy = torch.autograd.grad(ours, (x, y))
    rx, ry = torch.autograd.grad(ref, (x, y))
    assert torch.allclose(gx, rx, atol=1e-12) and torch.allclose(gy, ry, atol=1e-12)


def test_gradcheck():
    x = cloud(0, 6).requires_grad_(True)
    y = cloud(1, 5).requires_grad_(True)
    assert torch.autograd.gradcheck(sgf.chamfer_distance, (x, y))


def test_by_hand():
    x = torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=D)
    y = torch.tensor([[0.0, 0, 2]], dtype=D)
    # x -> y: (4 + 5) / 2; y -> x: 4
    assert sgf.chamfer_distance(x, y).item() == pytest.approx(4.5 + 4.0)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def direction(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 25), k=st.integers(0, 25), a=st.floats(0.0, 0.3),
       gap=st.floats(0.05, 0.15))
def test_value_of_a_shifted_lattice_with_extra_points_under_any_rigid_motion(seed, n, k, a, gap):
    """x: n points of a lattice of spacing 1; y: each of them moved by v (|v| = a), plus copies
    of k of them moved by w (|v| < |w| < 1/2). Every x's nearest y is its twin x + v, and every
    y's nearest x the point it came from, so D = |v|^2 + (n |v|^2 + k |w|^2) / (n + k), whatever
    rigid motion moves both clouds (one direction counted twice, a sum for a mean, or distances
    for squares all miss it)."""
    rng = np.random.default_rng(seed)
    x = rng.permutation(np.stack(np.meshgrid(*[np.arange(3.0)] * 3, indexing="ij"), -1).reshape(-1, 3))[:n]
    b = a + gap
    v, w = a * direction(rng), b * direction(rng)
    y = np.concatenate([x + v, x[rng.integers(0, n, k)] + w])
    expected = a ** 2 + (n * a ** 2 + k * b ** 2) / (n + k)
    R, t = random_rotation(rng), rng.uniform(-5, 5, 3)
    for p, q in ((x, y), (x @ R.T + t, y @ R.T + t)):
        d = sgf.chamfer_distance(torch.from_numpy(p), torch.from_numpy(q)).item()
        assert d == pytest.approx(expected, rel=1e-10, abs=1e-20)


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 40))
def test_zero_for_identical_clouds(seed, n):
    x = cloud(seed, n)
    assert sgf.chamfer_distance(x, x.clone()).item() == 0.0
    assert sgf.chamfer_distance(x, x.flip(0)).item() == 0.0


@settings(deadline=None)
@given(**clouds, perm_seed=st.integers(0, 2 ** 32 - 1), repeat=st.integers(2, 3))
def test_invariant_to_order_and_repetition(seed, n, m, perm_seed, repeat):
    x, y = cloud(seed, n), cloud(seed + 1, m)
    d = sgf.chamfer_distance(x, y).item()
    rng = np.random.default_rng(perm_seed)
    xp, yp = x[torch.from_numpy(rng.permutation(n))], y[torch.from_numpy(rng.permutation(m))]
    assert sgf.chamfer_distance(xp, yp).item() == pytest.approx(d, rel=1e-12)
    assert sgf.chamfer_distance(x.repeat(repeat, 1), y).item() == pytest.approx(d, rel=1e-12)
    assert sgf.chamfer_distance(x, y.repeat_interleave(repeat, 0)).item() == pytest.approx(d, rel=1e-12)


def test_float32():
    x, y = cloud(0, 300, dtype=torch.float32), cloud(1, 200, dtype=torch.float32)
    d32 = sgf.chamfer_distance(x, y)
    assert d32.dtype == torch.float32
    assert d32.item() == pytest.approx(sgf.chamfer_distance(x.double(), y.double()).item(), rel=1e-5)


def chunked_reference(x, y, chunk=2048):
    """Nearest squared distances by torch.cdist over row chunks (float64)."""
    def one_way(a, b):
        return torch.cat([torch.cdist(a[i:i + chunk], b).min(1).values ** 2
                          for i in range(0, len(a), chunk)]).mean()
    return (one_way(x, y) + one_way(y, x)).item()


def test_large_clouds_16384():
    x = cloud(0, 16384, dtype=torch.float32).requires_grad_(True)
    y = cloud(1, 16384, dtype=torch.float32) * 0.9 + 0.05
    d = sgf.chamfer_distance(x, y)
    d.backward()
    assert x.grad.shape == x.shape and torch.isfinite(x.grad).all()
    assert d.item() == pytest.approx(chunked_reference(x.detach().double(), y.double()), rel=1e-4)


# ----------------------------------------------------------------------------------------------
# The grid search (sgf._nearest_grid) against the brute-force scan
# ----------------------------------------------------------------------------------------------

KINDS = ("gaussian", "uniform", "clusters", "plane", "line", "lattice", "duplicates", "outlier", "identical")


def awkward_cloud(rng, kind, n):
    """[n,3] float64: ordinary clouds and the ones a uniform grid finds hard (tight clusters, zero
    extent along some axes, exact ties on cell-sized lattices, a far outlier, one repeated point)."""
    if kind == "gaussian":
        p = rng.normal(size=(n, 3))
    elif kind == "uniform":
        p = rng.uniform(-1, 1, (n, 3))
    elif kind == "clusters":
        p = rng.normal(size=(4, 3))[rng.integers(0, 4, n)] + 1e-3 * rng.normal(size=(n, 3))
    elif kind == "plane":
        p = np.concatenate([rng.uniform(-1, 1, (n, 2)), np.zeros((n, 1))], 1)
    elif kind == "line":
        p = np.outer(rng.uniform(-1, 1, n), [0.0, 1.0, 0.0])
    elif kind == "lattice":
        p = rng.integers(-3, 4, (n, 3)).astype(np.float64) * 0.25
    elif kind == "duplicates":
        p = rng.normal(size=(3, 3))[rng.integers(0, 3, n)]
    elif kind == "outlier":
        p = 1e-3 * rng.normal(size=(n, 3))
        p[rng.integers(n)] = [1e4, -2e4, 5e3]
    else:
        p = np.tile(rng.normal(size=(1, 3)), (n, 1))
    return torch.from_numpy(p + rng.normal(size=3))


def brute_force_nearest(x, y):
    """Squared distance to, and index of, the nearest y of each x; ties go to the lowest index."""
    return ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1).min(1)


@settings(deadline=None, max_examples=50)
@given(seed=st.integers(0, 2 ** 32 - 1), kind_x=st.sampled_from(KINDS), kind_y=st.sampled_from(KINDS),
       n=st.integers(1, 200), m=st.integers(1, 200))
@example(seed=0, kind_x="lattice", kind_y="lattice", n=200, m=200)  # ties, points on cell faces
@example(seed=1, kind_x="gaussian", kind_y="plane", n=200, m=200)  # zero extent along z
@example(seed=0, kind_x="gaussian", kind_y="identical", n=4, m=13)  # copies of one point: the scan's
# |a|^2 - 2 a.b + |b|^2 picked y[12] on another machine (issue 19), brute force y[0]
def test_grid_search_matches_brute_force(seed, kind_x, kind_y, n, m):
    rng = np.random.default_rng(seed)
    x, y = awkward_cloud(rng, kind_x, n), awkward_cloud(rng, kind_y, m)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sgf, "CHAMFER_GRID_MAX_SHARE", math.inf)  # search the grid even where a scan is cheaper
        index = sgf._nearest_grid(x, y)
    assert torch.equal(index, brute_force_nearest(x, y).indices)


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n=st.integers(1, 20), copies=st.integers(2, 64), distinct=st.integers(1, 3),
       dtype=st.sampled_from([torch.float32, torch.float64]))
@example(seed=1, n=1, copies=55, distinct=1, dtype=torch.float32)  # the scan by matrix product: y[52], not y[0]
def test_copies_of_a_point_tie_and_the_lowest_index_wins(seed, n, copies, distinct, dtype):
    """y holds `copies` copies of each of `distinct` points, shuffled: the nearest y of each x is
    the first copy of its nearest distinct point, in the scan and in the grid, in both dtypes."""
    rng = np.random.default_rng(seed)
    points = 3 * rng.normal(size=(distinct, 3)) + rng.normal(size=3)  # [distinct,3]
    owner = rng.permutation(np.repeat(np.arange(distinct), copies))  # y[j] is a copy of points[owner[j]]
    x = 3 * rng.normal(size=(n, 3))
    nearest = ((x[:, None] - points[None]) ** 2).sum(-1).argmin(1)  # [n] which distinct point
    expected = [int(np.flatnonzero(owner == p)[0]) for p in nearest]
    x, y = torch.from_numpy(x).to(dtype), torch.from_numpy(points[owner]).to(dtype)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sgf, "CHAMFER_GRID_MAX_SHARE", math.inf)  # the grid searches the crowded cells too
        assert sgf._nearest_scan(x, y).tolist() == expected
        assert sgf._nearest_grid(x, y).tolist() == expected


@settings(deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), kind_x=st.sampled_from(KINDS), kind_y=st.sampled_from(KINDS),
       n=st.integers(1, 40), m=st.integers(1, 40), chunk=st.sampled_from([1, 4, 8, 37]))
def test_tiny_chunks_give_the_brute_force_answer(seed, kind_x, kind_y, n, m, chunk):
    """With CHAMFER_CHUNK_ELEMENTS patched tiny, the scan takes x a row or a few at a time and the
    grid its queries one or a few at a time (chunk // 4 candidates): indices, value and gradients
    are the brute force's still."""
    rng = np.random.default_rng(seed)
    x = awkward_cloud(rng, kind_x, n).requires_grad_(True)
    y = awkward_cloud(rng, kind_y, m).requires_grad_(True)
    ref = brute_force_nearest(x.detach(), y.detach())
    back = brute_force_nearest(y.detach(), x.detach())
    expected = ref.values.mean() + back.values.mean()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sgf, "CHAMFER_CHUNK_ELEMENTS", chunk)
        patch.setattr(sgf, "CHAMFER_GRID_MAX_SHARE", math.inf)
        assert torch.equal(sgf._nearest_scan(x, y), ref.indices)
        assert torch.equal(sgf._nearest_grid(x, y), ref.indices)
        d = sgf.chamfer_distance(x, y)
    assert d.item() == pytest.approx(expected.item(), rel=1e-12, abs=1e-300)
    gx, gy = torch.autograd.grad(d, (x, y))
    pairs = ((x - y[ref.indices]) ** 2).sum(1).mean() + ((y - x[back.indices]) ** 2).sum(1).mean()
    rx, ry = torch.autograd.grad(pairs, (x, y))
    assert torch.allclose(gx, rx, atol=1e-12) and torch.allclose(gy, ry, atol=1e-12)


@pytest.mark.parametrize("kind_x,kind_y", [("gaussian", "gaussian"), ("uniform", "clusters"),
                                           ("plane", "gaussian"), ("line", "plane"), ("lattice", "lattice"),
                                           ("duplicates", "uniform"), ("outlier", "gaussian"),
                                           ("identical", "clusters")])
def test_grid_chamfer_matches_scan_value_and_gradient(kind_x, kind_y):
    """2500 x 2500 points: chamfer_distance takes the grid path (or its fallback) and gives the
    value and gradients of the nearest pairs the brute-force scan finds."""
    rng = np.random.default_rng(7)
    x = awkward_cloud(rng, kind_x, 2500).requires_grad_(True)
    y = awkward_cloud(rng, kind_y, 2500).requires_grad_(True)
    assert x.shape[0] * y.shape[0] >= sgf.CHAMFER_GRID_MIN_PAIRS
    ours = sgf.chamfer_distance(x, y)
    gx, gy = torch.autograd.grad(ours, (x, y))
    ref = ((x - y[sgf._nearest_scan(x, y)]) ** 2).sum(1).mean() + ((y - x[sgf._nearest_scan(y, x)]) ** 2).sum(1).mean()
    rx, ry = torch.autograd.grad(ref, (x, y))
    assert ours.item() == pytest.approx(ref.item(), rel=1e-12, abs=1e-300)
    assert torch.allclose(gx, rx, atol=1e-12) and torch.allclose(gy, ry, atol=1e-12)


@pytest.mark.parametrize("x,y,name", [
    (torch.zeros(0, 3), torch.zeros(4, 3), "x"),
    (torch.zeros(4, 3), torch.zeros(0, 3), "y"),
    (torch.zeros(4, 2), torch.zeros(4, 3), "x"),
    (torch.zeros(4, 3), torch.zeros(4, 3, 1), "y"),
    (torch.zeros(4), torch.zeros(4, 3), "x"),
    (torch.tensor([[0.0, float("nan"), 0]]), torch.zeros(4, 3), "x"),
    (torch.zeros(4, 3), torch.tensor([[0.0, 0, float("inf")]]), "y"),
    (torch.zeros(4, 3), torch.zeros(4, 3, dtype=torch.float64), "y"),  # float32 against float64
    (torch.zeros(4, 3, dtype=torch.float64), torch.zeros(4, 3), "y"),
    (torch.zeros(4, 3, dtype=torch.long), torch.zeros(4, 3, dtype=torch.long), "x"),  # integer clouds
])
def test_bad_input(x, y, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        sgf.chamfer_distance(x, y)
