"""Algorithm 1 (sgf.self_correcting_step): foresight, the Chamfer test d > tau and the rollback to
a^- + eps, with a stub robot (execute records its calls) and a chosen observed cloud."""
import functools
import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, strategies as st

import oracles
import sgf
import synthetic
import train


@functools.lru_cache(maxsize=None)
def setup():
    """A tiny policy whose f_predict really moves the scene, and one observation o."""
    cfg = synthetic.tiny_config()
    vocab = synthetic.vocabulary()
    torch.manual_seed(0)
    policy = sgf.ForesightPolicy(cfg, vocab)
    with torch.no_grad():
        policy.f_predict.mlp[-1].weight.normal_(0.0, 0.05)
        policy.f_predict.mlp[-1].bias.normal_(0.0, 0.05)
        policy.f_predict.mlp[-1].bias[0] = 0.5  # the gate: half-follow the gripper
    demo = synthetic.make_demo()
    o = train.collate([train.make_example(demo, 0, cfg, vocab)])
    return policy, o


@functools.lru_cache(maxsize=None)
def foresight():
    """What Algorithm 1 should predict, computed here through the policy's public pieces:
    a = decode(f_action(f_sem(o))), Omega+ = f_predict(f_reg(z), a); -> (a, means of Omega+)."""
    policy, o = setup()
    a, z = policy.act(o)
    with torch.no_grad():
        current, future = policy.foresee(z, o, a)
    assert (future["means"] - current["means"]).abs().max() > 1e-3  # the foresight is not trivial
    return a, future["means"][0]


A_PREV = {"position": torch.tensor([0.45, 0.05, 0.3]), "quaternion": torch.tensor([0.0, 1.0, 0.0, 0.0]),
          "gripper_open": True, "avoid_collisions": False}


class Robot:
    """execute(action) records the action and returns a fake observation token."""

    def __init__(self):
        self.calls = []

    def execute(self, action):
        self.calls.append(action)
        return f"observation {len(self.calls)}"


def run_step(cloud, tau, a_prev=A_PREV, seed=0):
    policy, o = setup()
    robot = Robot()
    seen = []

    def observe_cloud(observation):
        seen.append(observation)
        return cloud

    outcome = sgf.self_correcting_step(policy, o, a_prev, robot.execute, observe_cloud, tau,
                                       generator=torch.Generator().manual_seed(seed))
    assert seen == ["observation 1"]  # P+ comes from the observation after executing a
    return outcome, robot


def shifted_cloud(shift: float) -> torch.Tensor:
    _, predicted = foresight()
    return predicted + torch.tensor([shift, -0.5 * shift, 0.25 * shift])


def workspace():
    b = sgf.Config.bounds
    return torch.tensor(b[:3]), torch.tensor(b[3:])


# ----------------------------------------------------------------------------------------------
# Lines 3-14: the action, the foresight and d
# ----------------------------------------------------------------------------------------------

@given(shift=st.floats(0.0, 0.3), above=st.booleans())
@example(shift=0.0, above=True)  # the cloud is half the foresight's own points: d > 0 from one side only
@example(shift=0.3, above=False)
def test_executes_the_decoded_action_and_rolls_back_iff_the_chamfer_distance_exceeds_tau(shift, above):
    """Lines 3-17 with a finite tau: the decoded action is executed, d is Eq. (8) between the
    foresight and the observed cloud (against an independent brute-force Chamfer), and the step
    rolls back when d is 0.1 % above tau, never when it is 0.1 % below."""
    a, predicted = foresight()
    cloud = shifted_cloud(shift)[::2]
    expected = oracles.chamfer_np(predicted, cloud)
    tau = expected * (1 - 1e-3) if above else expected * (1 + 1e-3)
    outcome, robot = run_step(cloud, tau=tau)
    first = robot.calls[0]
    assert torch.equal(first["position"], a["position"][0])
    assert torch.equal(first["quaternion"], a["quaternion"][0])
    assert first["gripper_open"] == bool(a["gripper_open"][0]) and first["avoid_collisions"] == bool(a["avoid_collisions"][0])
    torch.testing.assert_close(outcome.predicted_points, predicted, rtol=0.0, atol=1e-6)
    assert torch.equal(outcome.observed_points, cloud)
    assert outcome.d == pytest.approx(expected, rel=1e-5, abs=1e-9) and outcome.distance == "chamfer_distance"
    assert outcome.rolled_back == above and len(robot.calls) == 1 + above
    if above:
        assert outcome.rollback_action is robot.calls[1] and outcome.observation == "observation 2"
        assert (robot.calls[1]["position"] - A_PREV["position"]).abs().max().item() < 0.01  # a^- + eps
    else:
        assert outcome.rollback_action is None and outcome.observation == "observation 1"


def test_a_given_actor_replaces_f_action_and_drives_the_foresight():
    """act() stands in for line 4 (the scheme wraps any policy): its action is executed and is
    the one f_predict is conditioned on."""
    policy, o = setup()
    planned = {"position": torch.tensor([[0.5, -0.1, 0.2]]), "quaternion": torch.tensor([[0.0, 1.0, 0.0, 0.0]]),
               "gripper_open": torch.tensor([0.0]), "avoid_collisions": torch.tensor([True])}
    robot = Robot()
    outcome = sgf.self_correcting_step(policy, o, A_PREV, robot.execute, lambda _: o["points"][0], math.inf,
                                       act=lambda: planned)
    assert torch.equal(robot.calls[0]["position"], planned["position"][0])
    assert robot.calls[0]["gripper_open"] is False and robot.calls[0]["avoid_collisions"] is True
    with torch.no_grad():
        _, future = policy.foresee(policy.f_sem(o["voxels"]), o, planned)
    torch.testing.assert_close(outcome.predicted_points, future["means"][0])


def test_a_given_distance_replaces_eq_8_in_line_14_and_is_named_in_the_outcome():
    """distance(P_tilde, P_plus, o_plus) stands in for Eq. (8): it sees the foresight, the observed
    cloud and the observation after a, its value is d, and the outcome names it."""
    policy, o = setup()
    _, predicted = foresight()
    cloud, seen = predicted[::2] + 0.01, []

    def share_far(P_tilde, P_plus, o_plus):
        seen.append((P_tilde, P_plus, o_plus))
        return 0.75

    robot = Robot()
    outcome = sgf.self_correcting_step(policy, o, A_PREV, robot.execute, lambda _: cloud, 0.5, distance=share_far)
    (P_tilde, P_plus, o_plus), = seen
    torch.testing.assert_close(P_tilde, predicted, rtol=0.0, atol=1e-6)
    assert torch.equal(P_plus, cloud) and o_plus == "observation 1"
    assert outcome.d == 0.75 and outcome.distance == "share_far" and outcome.rolled_back and len(robot.calls) == 2


def test_foresight_mask_selects_the_gaussians_that_count_for_d():
    """With o["foresight_mask"] (e.g. the robot's own points left out), line 12 keeps only the
    masked Gaussians' means, and d compares those with the cloud."""
    policy, o = setup()
    _, predicted = foresight()
    mask = torch.zeros(1, predicted.shape[0], dtype=torch.bool)
    mask[0, ::3] = True
    cloud = predicted[::2] + 0.01
    masked = dict(o, foresight_mask=mask)
    outcome = sgf.self_correcting_step(policy, masked, A_PREV, Robot().execute, lambda _: cloud, math.inf)
    torch.testing.assert_close(outcome.predicted_points, predicted[mask[0]], rtol=0.0, atol=1e-6)
    assert outcome.d == pytest.approx(sgf.chamfer_distance(predicted[mask[0]], cloud).item(), rel=1e-5)
    assert outcome.d != pytest.approx(sgf.chamfer_distance(predicted, cloud).item(), rel=1e-3)


def test_a_foresight_mask_that_selects_nothing_is_refused_before_anything_runs():
    """An all-False mask (every point the robot's) leaves no foresight: refused by name, before
    the robot moves, instead of silently comparing every Gaussian, robot included."""
    policy, o = setup()
    robot = Robot()
    empty = dict(o, foresight_mask=torch.zeros(1, o["points"].shape[1], dtype=torch.bool))
    with pytest.raises(ValueError, match="foresight_mask"):
        sgf.self_correcting_step(policy, empty, A_PREV, robot.execute, lambda _: o["points"][0], math.inf)


# ----------------------------------------------------------------------------------------------
# Lines 15-17: roll back to a^- + eps when d > tau, never otherwise
# ----------------------------------------------------------------------------------------------

@given(seed=st.integers(0, 2 ** 31 - 1), fraction=st.floats(0.0, 0.99))
@example(seed=0, fraction=0.0)
def test_d_above_tau_rolls_back_to_the_previous_action_plus_seeded_noise(seed, fraction):
    cloud = shifted_cloud(0.1)
    _, predicted = foresight()
    d = sgf.chamfer_distance(predicted, cloud).item()
    outcome, robot = run_step(cloud, tau=fraction * d, seed=seed)
    assert len(robot.calls) == 2 and outcome.rolled_back
    eps = torch.randn(3, generator=torch.Generator().manual_seed(seed)) * sgf.Config.rollback_noise
    back = robot.calls[1]
    assert torch.equal(back["position"], A_PREV["position"] + eps)
    assert torch.equal(back["quaternion"], A_PREV["quaternion"])
    assert back["gripper_open"] is A_PREV["gripper_open"] and back["avoid_collisions"] is A_PREV["avoid_collisions"]
    assert outcome.rollback_action is back and outcome.observation == "observation 2"
    assert torch.equal(A_PREV["position"], torch.tensor([0.45, 0.05, 0.3]))  # a^- itself is untouched


def test_rollback_noise_is_normal_with_the_configured_scale():
    """eps ~ N(0, 1) x 0.001 per axis: over 4000 draws the sample std is within 5% of 0.001 (its
    standard error is ~1.1%) and the mean within 4 standard errors of 0."""
    g = torch.Generator().manual_seed(1234)
    n, noise = 4000, sgf.Config.rollback_noise
    eps = torch.stack([sgf.rollback_target(A_PREV, noise, sgf.Config.bounds, g)["position"] - A_PREV["position"]
                       for _ in range(n)]).double()
    assert noise == 0.001
    np.testing.assert_allclose(eps.std(0).numpy(), noise, rtol=0.05)
    assert eps.mean(0).abs().max().item() < 4 * noise / math.sqrt(n)


@given(factor=st.floats(1.0, 1e6))
@example(factor=1.0)
def test_d_at_most_tau_never_rolls_back(factor):
    cloud = shifted_cloud(0.05)
    _, predicted = foresight()
    d = sgf.chamfer_distance(predicted, cloud).item()
    outcome, robot = run_step(cloud, tau=d * factor)
    assert len(robot.calls) == 1
    assert not outcome.rolled_back and outcome.rollback_action is None
    assert outcome.observation == "observation 1"


# ----------------------------------------------------------------------------------------------
# The rollback target stays in the workspace
# ----------------------------------------------------------------------------------------------

def coordinate(axis: int):
    lo, hi = workspace()
    lo, hi = float(lo[axis]), float(hi[axis])
    edge = st.sampled_from([lo, hi, lo + 1e-4, hi - 1e-4, float(np.nextafter(np.float32(hi), np.float32(0)))])
    return st.one_of(edge, st.floats(lo, hi, width=32))


@given(x=coordinate(0), y=coordinate(1), z=coordinate(2), seed=st.integers(0, 2 ** 31 - 1))
@example(x=sgf.Config.bounds[3], y=sgf.Config.bounds[4], z=sgf.Config.bounds[5], seed=0)
@example(x=sgf.Config.bounds[0], y=sgf.Config.bounds[1], z=sgf.Config.bounds[2], seed=0)
def test_rollback_target_stays_inside_the_workspace(x, y, z, seed):
    a_prev = dict(A_PREV, position=torch.tensor([x, y, z]))
    outcome, robot = run_step(shifted_cloud(0.2), tau=0.0, a_prev=a_prev, seed=seed)
    assert len(robot.calls) == 2
    lo, hi = workspace()
    p = robot.calls[1]["position"]
    assert bool((p >= lo).all()) and bool((p < hi).all()), p
    assert bool(sgf.in_bounds(p[None], sgf.Config.bounds).all())
    assert (p - a_prev["position"]).abs().max().item() < 0.01  # still near a^-
    # larger noise pushes far past the edges; the target is still clamped inside
    far = sgf.rollback_target(a_prev, 0.5, sgf.Config.bounds, torch.Generator().manual_seed(seed))["position"]
    assert bool((far >= lo).all()) and bool((far < hi).all()), far
