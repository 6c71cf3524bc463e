"""Losses: the self-supervised photometric consistency and the supervised primary losses."""

from .photometric import PhotometricConsistencyLoss, PhotometricMaps
from .primary import CascadeDepthLoss, ExpectationDepthLoss, HypothesisCrossEntropyLoss

__all__ = ["CascadeDepthLoss", "ExpectationDepthLoss", "HypothesisCrossEntropyLoss", "PhotometricConsistencyLoss",
           "PhotometricMaps"]
