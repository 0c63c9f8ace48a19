"""Lightning DataModules over ddpwm MCAP datasets (the library below never imports them)."""

from ddpwm.datamodules.trajectory import TrajectoryDataModule

__all__ = ["TrajectoryDataModule"]
