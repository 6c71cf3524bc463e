"""Losses: the self-supervised photometric consistency and the supervised primary losses."""

from .photometric import PhotometricConsistencyLoss, PhotometricMaps, resize_images
from .primary import CascadeDepthLoss, ExpectationDepthLoss, HypothesisCrossEntropyLoss

__all__ = ["CascadeDepthLoss", "ExpectationDepthLoss", "HypothesisCrossEntropyLoss", "PhotometricConsistencyLoss",
           "PhotometricMaps", "resize_images"]
