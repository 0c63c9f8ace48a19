"""Episode videos are written atomically: a complete mp4 or, on any error, nothing new (and no temp files)."""

import cv2
import numpy as np
import pytest

from ddpwm.planning.video import MIN_PANEL_PX, episode_frame, side_by_side, upscale, write_video


def frames(n, h=16, w=24):
    return [np.full((h, w, 3), 10 * i, np.uint8) for i in range(n)]


def test_write_video_is_complete_and_leaves_no_temp_files(tmp_path):
    path = write_video(tmp_path / "videos" / "episode_000.mp4", frames(5), fps=5)
    assert [p.name for p in path.parent.iterdir()] == ["episode_000.mp4"]
    cap = cv2.VideoCapture(str(path))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 24
    cap.release()


def test_a_failed_write_keeps_the_old_video_and_no_temp_files(tmp_path):
    path = write_video(tmp_path / "episode_000.mp4", frames(3))
    before = path.read_bytes()
    bad = frames(4) + [np.zeros((8, 8, 3), np.uint8)]
    with pytest.raises(ValueError, match=r"episode_000.mp4: frames must all be \(16, 24, 3\) uint8"):
        write_video(path, bad)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["episode_000.mp4"]
    with pytest.raises(ValueError, match="no frames"):
        write_video(tmp_path / "empty.mp4", [])
    assert not (tmp_path / "empty.mp4").exists()


def test_side_by_side_resizes_to_a_common_height():
    out = side_by_side([np.zeros((16, 16, 3), np.uint8), np.zeros((8, 12, 3), np.uint8)])
    assert out.shape == (16, 16 + 24, 3)


def test_panels_are_upscaled_by_an_integer_factor_to_at_least_256_px():
    assert MIN_PANEL_PX == 256
    for side, factor in [(16, 16), (56, 5), (64, 4), (224, 2), (256, 1), (300, 1)]:
        img = np.random.default_rng(side).integers(0, 255, (side, side, 3), dtype=np.uint8)
        big = upscale(img)
        assert big.shape == (side * factor, side * factor, 3)
        assert np.array_equal(big[::factor, ::factor], img)  # nearest neighbour: each pixel a factor x factor block
        assert np.array_equal(big[factor - 1 :: factor, factor - 1 :: factor], img)


def test_episode_frame_real_goal_and_imagined_panels():
    real, goal = np.full((64, 64, 3), 10, np.uint8), np.full((64, 64, 3), 20, np.uint8)
    assert episode_frame([real, goal]).shape == (256, 512, 3)
    imagined = np.full((56, 56, 3), 30, np.uint8)  # a decoder may decode at another size: brought to the same height
    frame = episode_frame([real, goal, imagined])
    assert frame.shape == (256, 768, 3)
    assert (frame[:, :256] == 10).all() and (frame[:, 256:512] == 20).all() and (frame[:, 512:] == 30).all()
