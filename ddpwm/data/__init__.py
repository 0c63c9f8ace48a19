"""Trajectory data on MCAP: the layout (:mod:`.format`), writer, reader, manifest (:mod:`.manifest`), collection,
ingestion, feature cache."""

from ddpwm.data.format import FORMAT_VERSION, DatasetFormatError, Episode
from ddpwm.data.reader import TrajectoryDataset
from ddpwm.data.writer import ShardWriter, dataset_record, write_shard

__all__ = ["FORMAT_VERSION", "DatasetFormatError", "Episode", "ShardWriter", "TrajectoryDataset",
           "dataset_record", "write_shard"]
