"""Adapters between mvstta and MVS model families: how to call a model and where its depth and cameras are."""

from .base import CascadeAdapter, ModelAdapter, ModelSplit, PhotoTarget, ProjectionAdapter, auto_adapter
from .expectation import ExpectationDepth
from .geomvsnet import GeoMVSNetAdapter
from .mvsformer import MVSFormerPPAdapter

__all__ = ["CascadeAdapter", "ExpectationDepth", "GeoMVSNetAdapter", "MVSFormerPPAdapter", "ModelAdapter", "ModelSplit",
           "PhotoTarget", "ProjectionAdapter", "auto_adapter"]
