"""Lightning DataModules over ddpwm MCAP datasets."""

from datamodules.trajectory import TrajectoryDataModule, WindowSet, split_episodes, window_index

__all__ = ["TrajectoryDataModule", "WindowSet", "split_episodes", "window_index"]
