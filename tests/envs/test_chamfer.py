"""Chamfer distance: zero for identical sets, symmetric, batched, equal to a brute-force NumPy reference."""

import numpy as np
import pytest
import torch

from ddpwm.envs.chamfer import chamfer_distance


def brute_force(a: np.ndarray, b: np.ndarray) -> float:
    """Loops over points: mean over a of the distance to the nearest b, plus the same from b to a."""
    def one_way(p, q):
        return np.mean([min(np.sqrt(((x - y) ** 2).sum()) for y in q) for x in p])

    return one_way(a, b) + one_way(b, a)


def test_identical_sets_give_exactly_zero():
    pts = np.random.default_rng(0).uniform(-3, 3, size=(500, 2))
    assert float(chamfer_distance(pts, pts)) == 0.0
    shuffled = pts[np.random.default_rng(1).permutation(len(pts))]
    assert float(chamfer_distance(pts, shuffled)) == 0.0  # order does not matter


def test_matches_numpy_reference_and_is_symmetric():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(37, 2)), rng.normal(size=(53, 2)) + 0.5
    ref = brute_force(a, b)
    np.testing.assert_allclose(float(chamfer_distance(a, b)), ref, rtol=1e-12)
    np.testing.assert_allclose(float(chamfer_distance(b, a)), ref, rtol=1e-12)
    a3, b3 = rng.normal(size=(20, 3)), rng.normal(size=(30, 3))  # any dimension
    np.testing.assert_allclose(float(chamfer_distance(a3, b3)), brute_force(a3, b3), rtol=1e-12)


def test_batched_matches_per_item_and_broadcasts_a_single_goal():
    rng = np.random.default_rng(3)
    a = torch.as_tensor(rng.normal(size=(5, 40, 2)))
    b = torch.as_tensor(rng.normal(size=(5, 60, 2)))
    cd = chamfer_distance(a, b, chunk=2)  # chunks of 2, 2, 1
    assert cd.shape == (5,) and cd.dtype == torch.float64
    for i in range(5):
        np.testing.assert_allclose(float(cd[i]), brute_force(a[i].numpy(), b[i].numpy()), rtol=1e-12)
    goal = b[0]  # (M, 2) against a batch of states
    expected = [brute_force(x.numpy(), goal.numpy()) for x in a]
    np.testing.assert_allclose(chamfer_distance(a, goal).numpy(), expected, rtol=1e-12)


def test_a_shift_costs_twice_its_length_for_far_apart_copies():
    pts = np.stack([np.linspace(0, 1, 11), np.zeros(11)], axis=1)  # a segment, shifted perpendicular by 2
    assert float(chamfer_distance(pts, pts + [0.0, 2.0])) == pytest.approx(4.0)


@pytest.mark.parametrize(
    "a, b",
    [(np.zeros((4, 2)), np.zeros((4, 3))), (np.zeros((0, 2)), np.zeros((3, 2))), (np.zeros(4), np.zeros(4))],
)
def test_bad_shapes_raise(a, b):
    with pytest.raises(ValueError, match="chamfer_distance"):
        chamfer_distance(a, b)
