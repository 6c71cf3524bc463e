"""Data: procedural scenes (and, later, readers for MVS dataset formats)."""
