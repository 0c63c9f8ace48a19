"""Episode videos are written atomically: a complete mp4 or, on any error, nothing new (and no temp files)."""

import cv2
import numpy as np
import pytest

from ddpwm.planning.video import side_by_side, write_video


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
