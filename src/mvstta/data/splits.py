"""The standard scene splits of DTU (MVSNet's 79 / 18 / 22 scans) and BlendedMVS (its 7 validation scenes).

Facts of the public datasets, written here so that a test scan cannot reach training by folder discovery:
``DTUTrainDataset(root, split="train")`` reads exactly the training scans and refuses a listed scan that is
absent. BlendedMVS publishes its validation list; its training split is every other scene.
"""

from __future__ import annotations

__all__ = ["BLENDEDMVS_VAL", "DTU_SPLITS", "split_scenes"]


def _scans(numbers: str) -> tuple[str, ...]:
    return tuple(f"scan{n}" for n in numbers.split())


DTU_SPLITS: dict[str, tuple[str, ...]] = {
    "train": _scans("2 6 7 8 14 16 18 19 20 22 30 31 36 39 41 42 44 45 46 47 50 51 52 53 55 57 58 60 61 63 64 65 "
                    "68 69 70 71 72 74 76 83 84 85 87 88 89 90 91 92 93 94 95 96 97 98 99 100 101 102 103 104 105 "
                    "107 108 109 111 112 113 115 116 119 120 121 122 123 124 125 126 127 128"),
    "val": _scans("3 5 17 21 28 35 37 38 40 43 56 59 66 67 82 86 106 117"),
    "test": _scans("1 4 9 10 11 12 13 15 23 24 29 32 33 34 48 49 62 75 77 110 114 118"),
}

BLENDEDMVS_VAL: tuple[str, ...] = (
    "5b7a3890fc8fcf6781e2593a", "5c189f2326173c3a09ed7ef3", "5b950c71608de421b1e7318f", "5a6400933d809f1d8200af15",
    "59d2657f82ca7774b1ec081d", "5ba19a8a360c7c30c1c169df", "59817e4a1bd4b175e7038d19",
)


def split_scenes(dataset: str, split: str, present: list[str]) -> list[str]:
    """The scenes of ``split`` (``"train"``, ``"val"``, ``"test"``) of ``dataset`` (``"dtu"`` or
    ``"blendedmvs"``), given the scenes ``present`` in the tree (BlendedMVS's training split is every present
    scene outside its validation list).

    Raises:
        ValueError: an unknown split, or scenes of the split that are not present (named).
    """
    if dataset == "dtu":
        if split not in DTU_SPLITS:
            raise ValueError(f"split must be one of {sorted(DTU_SPLITS)} for DTU, got {split!r}")
        wanted = list(DTU_SPLITS[split])
    elif dataset == "blendedmvs":
        if split not in ("train", "val"):
            raise ValueError(f"split must be 'train' or 'val' for BlendedMVS, got {split!r}")
        wanted = list(BLENDEDMVS_VAL) if split == "val" else [s for s in present if s not in BLENDEDMVS_VAL]
    else:
        raise ValueError(f"no standard splits for {dataset!r}")
    absent = [s for s in wanted if s not in set(present)]
    if absent:
        raise ValueError(f"the {dataset} {split!r} split lists {len(absent)} scene(s) that are not in the dataset: "
                         f"{absent[:10]}{' ...' if len(absent) > 10 else ''}")
    return wanted
