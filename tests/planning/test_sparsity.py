"""The planning records' k: the patches a sparse model's localizer flagged per predicted frame, counted by hooks
that leave the predictions unchanged; null for a dense model."""

import sys
from pathlib import Path

import torch

from ddpwm.models import DDPWM, DenseWM
from ddpwm.planning.sparsity import SparsityMeter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "models"))
from models_tiny import spread_localizer, tiny_ddpwm, tiny_dense  # noqa: E402


def _inputs(B=6, H=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    z0 = {"visual": torch.randn(B, 1, 16, 32, generator=g), "proprio": torch.randn(B, 1, 5, generator=g)}
    return z0, torch.randn(B, H, 4, generator=g)


def test_the_meter_counts_the_localizers_flags_and_k_of_every_predicted_frame():
    torch.manual_seed(0)
    wm = DDPWM(tiny_ddpwm()).eval()
    spread_localizer(wm)
    z0, actions = _inputs()
    with torch.no_grad():
        torch.manual_seed(1)  # the static padding is drawn from the global RNG
        plain = wm.rollout(z0, actions[:, :1])
        torch.manual_seed(1)
        with SparsityMeter(wm) as meter:
            metered = wm.rollout(z0, actions[:, :1])
        # by hand: the one step of a 1-step rollout
        tokens = wm.tokens(z0, actions[:, :1])
        mask = wm.mask(wm.localize(wm.fuse(tokens)))
        idx, _ = wm.select(mask)
    torch.testing.assert_close(metered["visual"], plain["visual"], rtol=0, atol=0)  # hooks change nothing
    s = meter.summary()
    counts = mask.sum(1).float()
    assert 0 < counts.mean() < 16 and counts.min() != counts.max()  # a mask that is neither empty nor full
    assert s["predictions"] == 6 and abs(s["changed_mean"] - counts.mean().item()) < 1e-6
    assert s["k_mean"] == idx.shape[1] == max(4, int(counts.max()))
    with torch.no_grad():  # after the block the hooks are gone
        wm.rollout(z0, actions)
    assert meter.summary() == s
    with SparsityMeter(wm) as meter3, torch.no_grad():
        wm.rollout(z0, actions)  # 3 steps: 3 predicted frames per row
    assert meter3.summary()["predictions"] == 18


def test_a_dense_model_has_no_k():
    wm = DenseWM(tiny_dense()).eval()
    z0, actions = _inputs()
    with SparsityMeter(wm) as meter, torch.no_grad():
        wm.rollout(z0, actions[:, :1])
    assert not meter.active and meter.summary() == {"changed_mean": None, "k_mean": None, "predictions": 0}


def test_the_meters_counts_survive_a_resume():
    """A resumed evaluation (ddpwm.planning.progress) restores the counts of its interrupted part: the summary
    is that of all the frames predicted by both."""
    torch.manual_seed(0)
    wm = DDPWM(tiny_ddpwm()).eval()
    spread_localizer(wm)
    z0, actions = _inputs()
    with torch.no_grad():
        with SparsityMeter(wm) as both:
            wm.rollout(z0, actions[:, :1])
            wm.rollout(z0, actions)
        with SparsityMeter(wm) as first:
            wm.rollout(z0, actions[:, :1])
        with SparsityMeter(wm) as second:
            wm.rollout(z0, actions)
    second.load_state_dict(first.state_dict())
    assert second.summary()["predictions"] == both.summary()["predictions"] == 24
    assert abs(second.summary()["changed_mean"] - both.summary()["changed_mean"]) < 1e-6
    assert abs(second.summary()["k_mean"] - both.summary()["k_mean"]) < 1e-6
