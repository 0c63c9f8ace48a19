"""The planar tasks' tools: vectorised stepping and the gallery demo (tiny settings); the benchmark script is
tested in tests/bench/test_bench_envs.py."""

import cv2
import gymnasium as gym
import numpy as np

import ddpwm.envs  # noqa: F401  (registers the ids)
from ddpwm.envs import gallery

PLANAR = ["pusht", "pointmaze", "wall"]


def test_async_vector_env_steps_every_planar_task():
    for name in PLANAR:
        vec = gym.vector.AsyncVectorEnv([lambda n=name: gym.make(ddpwm.envs.env_id(n), image_size=32)] * 2)
        try:
            obs, info = vec.reset(seed=[1, 2])
            assert obs["visual"].shape == (2, 32, 32, 3) and obs["visual"].dtype == np.uint8
            assert not np.array_equal(info["state"][0], info["state"][1])  # different seeds, different starts
            vec.action_space.seed(0)
            for _ in range(3):
                obs, reward, terminated, truncated, info = vec.step(vec.action_space.sample())
            assert info["state"].shape[0] == 2 and np.all(np.isfinite(info["state"]))
        finally:
            vec.close()


def test_gallery_writes_a_picture_grid(tmp_path):
    written = gallery.main(["--out", str(tmp_path), "--envs", *PLANAR, "--steps", "4", "--frames", "3",
                            "--image-size", "32"])
    assert set(written) == {*PLANAR, "gallery"}
    grid = cv2.imread(written["gallery"])
    assert grid.shape == (3 * (32 + 4) + 4, 3 * (32 + 4) + 4, 3)  # 3 rows (envs) x 3 frames, 4-px padding
    row = cv2.imread(written["wall"])
    assert row.shape == (32 + 8, 3 * (32 + 4) + 4, 3)

