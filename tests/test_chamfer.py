"""sgf.chamfer_distance, Eq. (8), against the O(NM) loop and its properties."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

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


@settings(deadline=None)
@given(**clouds)
def test_symmetric_and_nonnegative(seed, n, m):
    x, y = cloud(seed, n), cloud(seed + 1, m)
    d = sgf.chamfer_distance(x, y)
    assert d.item() >= 0
    assert d.item() == pytest.approx(sgf.chamfer_distance(y, x).item(), rel=1e-12)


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
