"""The goal cost and the sparse MPC cost mask (Eq. 4)."""

import numpy as np
import pytest
import torch

from ddpwm.planning.cost import cost_mask, goal_cost


def _scene(box_xy, size=56):
    img = np.full((size, size, 3), 255, np.uint8)
    x, y = box_xy
    img[y : y + 8, x : x + 8] = (143, 163, 184)  # a Push-T-coloured square
    return img


def test_mask_identical_images_is_empty():
    img = np.stack([_scene((10, 10)), _scene((30, 20))])
    m = cost_mask(img, img.copy(), grid=7, threshold=0.1, dilation=1)
    assert m.shape == (2, 49) and m.dtype == torch.bool
    assert not m.any()


def test_mask_covers_moved_object_old_and_new_place():
    cur, goal = _scene((8, 8))[None], _scene((40, 32))[None]  # 8 px patches on a 7 x 7 grid
    m = cost_mask(cur, goal, grid=7, threshold=0.1, dilation=0).reshape(7, 7)
    expected = np.zeros((7, 7), bool)
    expected[1, 1] = True  # old place: pixels 8..15
    expected[4, 5] = True  # new place: rows 32..39, cols 40..47
    assert np.array_equal(m.numpy(), expected)
    dil = cost_mask(cur, goal, grid=7, threshold=0.1, dilation=1).reshape(7, 7)
    assert dil[0:3, 0:3].all() and dil[3:6, 4:7].all() and int(dil.sum()) == 18
    # a grid that does not divide the image (adaptive pooling) and float images give the same place
    m2 = cost_mask(cur.astype(np.float32) / 255, goal.astype(np.float32) / 255, grid=7, threshold=0.1, dilation=0)
    assert torch.equal(m2.reshape(7, 7), m)
    assert cost_mask(cur, goal, grid=5, threshold=0.1, dilation=0).any()


def test_mask_threshold_ignores_faint_differences():
    cur = _scene((8, 8))[None]
    goal = cur.copy()
    goal[0, 0, 0] = 250  # one faint pixel
    assert not cost_mask(cur, goal, grid=7, threshold=0.1, dilation=1).any()


def test_mask_bad_input():
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        cost_mask(np.zeros((2, 3, 8, 8), np.uint8), np.zeros((2, 3, 8, 8), np.uint8), grid=2, threshold=0.1, dilation=1)
    with pytest.raises(ValueError, match="differ in shape"):
        cost_mask(np.zeros((1, 8, 8, 3), np.uint8), np.zeros((1, 16, 16, 3), np.uint8), grid=2, threshold=0.1, dilation=1)


def test_goal_cost_dense_masked_and_proprio():
    g = torch.Generator().manual_seed(0)
    goal = {"visual": torch.randn(1, 4, 3, generator=g), "proprio": torch.zeros(1, 2)}
    pred = {"visual": goal["visual"].repeat(2, 1, 1).clone(), "proprio": torch.tensor([[1.0, 1.0], [0.0, 0.0]])}
    pred["visual"][:, 0] += 2.0  # patch 0 wrong by 2 in every channel -> squared error 4
    dense = goal_cost(pred, goal, None, alpha=0.0)
    assert torch.allclose(dense, torch.tensor([1.0, 1.0]))  # 4 / 4 patches
    mask = torch.tensor([[True, False, False, False], [False, True, False, False]])
    masked = goal_cost(pred, goal, mask, alpha=0.0)
    assert torch.allclose(masked, torch.tensor([4.0, 0.0]))  # only patch 0 / only patch 1 count
    with_p = goal_cost(pred, goal, mask, alpha=0.5)
    assert torch.allclose(with_p, torch.tensor([4.5, 0.0]))
    empty = torch.zeros(2, 4, dtype=torch.bool)  # nothing differs: falls back to all patches
    assert torch.allclose(goal_cost(pred, goal, empty, alpha=0.0), dense)


def test_goal_cost_mask_normalisation_by_hand():
    """Eq. 4 (``mask_norm="all"``) divides the masked squared error by all N patches, ``"masked"`` by |M|."""
    # 2 samples, N = 4 patches, D = 2; squared error per patch (mean over D): sample 0 [1, 4, 0, 9], sample 1 [2, 0, 0, 0]
    pred = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [0.0, 0.0], [3.0, 3.0]],
                         [[1.0, 1.7320508], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    goal = {"visual": torch.zeros(1, 4, 2), "proprio": torch.zeros(1, 1)}
    z = {"visual": pred, "proprio": torch.tensor([[2.0], [0.0]])}
    mask = torch.tensor([[True, True, False, False], [True, False, False, False]])
    eq4 = goal_cost(z, goal, mask, alpha=0.5, mask_norm="all")
    masked = goal_cost(z, goal, mask, alpha=0.5, mask_norm="masked")
    # sample 0: masked sum 1 + 4 = 5 -> 5 / 4 (Eq. 4) or 5 / 2; proprio 4 x alpha 0.5 = 2
    assert torch.allclose(eq4, torch.tensor([5 / 4 + 2.0, 2 / 4]), atol=1e-5)
    assert torch.allclose(masked, torch.tensor([5 / 2 + 2.0, 2 / 1]), atol=1e-5)
    # an empty mask falls back to all patches under both
    empty = torch.zeros(2, 4, dtype=torch.bool)
    assert torch.allclose(goal_cost(z, goal, empty, 0.0, "all"), goal_cost(z, goal, None, 0.0))
    with pytest.raises(ValueError, match="mask_norm"):
        goal_cost(z, goal, mask, mask_norm="sum")
