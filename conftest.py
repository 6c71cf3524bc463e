"""Doctest namespace: examples in docstrings may use torch and the public names."""

import pytest
import torch

import mvstta


@pytest.fixture(autouse=True)
def _doctest_names(doctest_namespace):
    doctest_namespace["torch"] = torch
    for name in mvstta.__all__:
        doctest_namespace[name] = getattr(mvstta, name)
