"""Datasets, normalization statistics and chunking."""

from vla_adapter.data.normalize import NORM_MODES, Normalizer

__all__ = ["NORM_MODES", "Normalizer"]
