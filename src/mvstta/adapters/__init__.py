"""Adapters between mvstta and MVS model families: how to call a model and where its depth and cameras are."""

from .auto import auto_adapter
from .base import ModelAdapter, ModelSplit, PhotoTarget, training_size
from .cascade import CascadeAdapter
from .expectation import ExpectationDepth
from .geomvsnet import GeoMVSNetAdapter
from .mvsformer import MVSFormerPPAdapter
from .projection import ProjectionAdapter

__all__ = ["CascadeAdapter", "ExpectationDepth", "GeoMVSNetAdapter", "MVSFormerPPAdapter", "ModelAdapter", "ModelSplit",
           "PhotoTarget", "ProjectionAdapter", "auto_adapter", "training_size"]
