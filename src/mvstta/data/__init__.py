"""Data: readers for the MVSNet-family formats and datasets over them (DTU, BlendedMVS, plain folders);
procedural scenes in `mvstta.data.synthetic`."""

from .batches import ground_truth, to_device
from .datasets import (
    BlendedMVSDataset,
    DTUTestDataset,
    DTUTrainDataset,
    FolderDataset,
    MVSDataset,
    detect_layout,
    open_dataset,
)
from .io import (
    Camera,
    MVSFormatError,
    read_cam,
    read_image,
    read_pfm,
    read_pfm_shape,
    write_cam,
    write_image,
    write_pfm,
)
from .pairs import read_pair, write_pair

__all__ = [
    "BlendedMVSDataset",
    "Camera",
    "DTUTestDataset",
    "DTUTrainDataset",
    "FolderDataset",
    "MVSDataset",
    "MVSFormatError",
    "detect_layout",
    "ground_truth",
    "open_dataset",
    "read_cam",
    "read_image",
    "read_pair",
    "read_pfm",
    "read_pfm_shape",
    "to_device",
    "write_cam",
    "write_image",
    "write_pair",
    "write_pfm",
]
