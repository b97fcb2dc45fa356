"""Datasets, normalization statistics and chunking.

Only light modules are imported here; ``vla_adapter.data.generate`` (the simulators) is imported on use.
"""

from vla_adapter.data.chunking import ChunkedDataset, collate
from vla_adapter.data.lerobot import FeatureMap, LeRobotDataset
from vla_adapter.data.normalize import NORM_MODES, Normalizer
from vla_adapter.data.stats import compute_stats, load_stats, save_stats
from vla_adapter.data.writer import LeRobotWriter

__all__ = [
    "NORM_MODES", "ChunkedDataset", "FeatureMap", "LeRobotDataset", "LeRobotWriter", "Normalizer", "collate",
    "compute_stats", "load_stats", "save_stats",
]  # fmt: skip
