import pytest
import torch

from ddpwm.models.labels import subpatch_change_labels, subpatch_change_magnitude


@pytest.mark.parametrize("grid,patch,row,col,p,q", [(4, 14, 2, 1, 1, 0), (14, 14, 5, 9, 0, 1), (6, 14, 0, 5, 1, 1)])
def test_one_patch_changes_flags_that_patch_and_subpatch(grid, patch, row, col, p, q):
    S, half = grid * patch, patch // 2
    prev = torch.full((1, 3, S, S), 100, dtype=torch.uint8)
    nxt = prev.clone()
    r0, c0 = row * patch + p * half, col * patch + q * half
    nxt[:, :, r0 : r0 + half, c0 : c0 + half] = 250  # one sub-patch of one patch changes
    labels = subpatch_change_labels(prev, nxt, grid)
    assert labels.shape == (1, grid * grid, 4)
    flagged = labels[0].nonzero().tolist()
    assert flagged == [[row * grid + col, p * 2 + q]]


def test_whole_patch_change_flags_its_four_subpatches_only():
    grid, patch = 4, 14
    prev = torch.zeros(2, 3, 56, 56)
    nxt = prev.clone()
    nxt[1, :, 14:28, 42:56] = 1.0  # patch (1, 3) of sample 1
    labels = subpatch_change_labels(prev, nxt, grid)
    assert labels[0].sum() == 0
    assert labels[1, 1 * grid + 3].tolist() == [1, 1, 1, 1]
    assert labels[1].sum() == 4


def test_magnitude_value_and_threshold():
    # a grey step of 0.1 in [0, 1] units is 0.2 in [-1, 1] units; summed over 3 channels: sqrt(3 * 0.04)
    prev = torch.zeros(1, 3, 28, 28)
    nxt = prev + 0.1
    mag = subpatch_change_magnitude(prev, nxt, grid=2)
    assert torch.allclose(mag, torch.full_like(mag, (3 * 0.04) ** 0.5), atol=1e-5)
    assert subpatch_change_labels(prev, nxt, 2, threshold=0.4).sum() == 0
    assert subpatch_change_labels(prev, nxt, 2, threshold=0.3).sum() == 16


def test_resize_to_encoder_resolution_and_leading_dims():
    g = torch.Generator().manual_seed(0)
    prev = torch.randint(0, 256, (2, 5, 3, 112, 112), dtype=torch.uint8, generator=g)
    nxt = prev.clone()
    nxt[1, 3, :, 0:28, 0:28] = 255
    labels = subpatch_change_labels(prev, nxt, 4, image_size=56)
    assert labels.shape == (2, 5, 16, 4)
    small = [torch.nn.functional.interpolate(x.reshape(-1, 3, 112, 112).float() / 255, size=(56, 56),
                                             mode="bilinear", antialias=True) for x in (prev, nxt)]
    expected = subpatch_change_labels(*small, 4).view(2, 5, 16, 4)
    assert torch.equal(labels, expected)
    assert labels[1, 3, 0].tolist() == [1, 1, 1, 1] and labels[0].sum() == 0 and labels[1, :3].sum() == 0


def test_feature_mode():
    prev = torch.zeros(1, 16, 8)
    nxt = prev.clone()
    nxt[0, 7] = 50.0
    labels = subpatch_change_labels(prev, nxt, 4, mode="feature")
    assert labels[0, 7].tolist() == [1, 1, 1, 1] and labels.sum() == 4
    assert subpatch_change_labels(prev, nxt, 4, mode="feature", threshold=1000).sum() == 0
    with pytest.raises(ValueError, match="mode"):
        subpatch_change_labels(prev, nxt, 4, mode="nope")


def test_patch_granularity_dilutes_a_small_change_that_subpatch_labels_catch():
    """Table 7's patch-level baseline: the change is averaged over the whole patch, so a faint change filling a
    small corner is lost where the 2x2 sub-patch labels flag exactly its sub-patch."""
    prev = torch.zeros(1, 3, 28, 28)  # grid 2: patches of 14 px, sub-patches of 7 px
    nxt = prev.clone()
    nxt[0, :, 0:4, 0:4] = 0.0758  # sub-patch cell value ~0.150 > 0.1; whole-patch value ~0.075 < 0.1
    sub = subpatch_change_labels(prev, nxt, 2, "pixel", 0.1)
    patch = subpatch_change_labels(prev, nxt, 2, "pixel", 0.1, granularity="patch")
    assert sub[0, 0].tolist() == [1.0, 0.0, 0.0, 0.0] and sub[0, 1:].sum() == 0
    assert patch.sum() == 0
    nxt[0, :, 14:28, 0:14] = 1.0  # all of patch 2 (row 1, col 0) changes strongly
    patch = subpatch_change_labels(prev, nxt, 2, "pixel", 0.1, granularity="patch")
    assert patch[0].tolist() == [[0.0] * 4, [0.0] * 4, [1.0] * 4, [0.0] * 4]
    with pytest.raises(ValueError, match="granularity"):
        subpatch_change_labels(prev, nxt, 2, "pixel", 0.1, granularity="pixel")
