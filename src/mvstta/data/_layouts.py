"""Where each dataset tree keeps its files (private): one frozen `FileLayout` of path templates per tree.

Templates are relative to the dataset root and filled by `str.format` with ``scene`` (the scene name),
``vid`` (the view id; the reference view for ground truth), ``vid1`` (``vid + 1``, for DTU's 1-based image
names) and ``light`` (the light index of DTU training items, ``None`` elsewhere).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from .io import _natural_key

__all__ = ["BLENDEDMVS", "DTU_TEST", "DTU_TRAIN", "FOLDER", "FileLayout", "Sample", "sorted_dirs"]


@dataclass(frozen=True)
class Sample:
    """One item: a scene, a reference view, its source views in ``pair.txt`` order, and (DTU training) a light."""

    scene: str
    ref: int
    sources: tuple[int, ...]
    light: int | None = None


def sorted_dirs(folder: Path, pattern: str = "*") -> list[Path]:
    """The folders matching ``pattern`` under ``folder``, in natural order of their names."""
    return sorted((p for p in folder.glob(pattern) if p.is_dir()), key=lambda p: _natural_key(p.name))


@dataclass(frozen=True)
class FileLayout:
    """The files of one dataset tree, as path templates relative to the root (see the module docstring).

    Attributes:
        scene_dir: the folder of scene ``{scene}``; its last component is ``{scene}`` plus an optional suffix
            (DTU training: ``"{scene}_train"``) that scene names drop (``"scan1_train"`` is scene ``"scan1"``).
        scene_glob: what ``{scene}`` matches when the scenes are discovered (``"*"``, ``"scan*"``).
        scene_marker: a sub-folder every discovered scene folder must hold, or ``None``.
        pair: the ``pair.txt`` of a scene.
        images: the image of a view; where several are given, the first that exists (``.jpg``, else ``.png``).
        cam: the cam file of a view.
        depth: the ground-truth depth (PFM) of a reference view, or ``None``.
        mask: a mask image of a reference view, used where the file exists, or ``None``.
        depth_raw, mask_raw: full-resolution ground truth and its mask (DTU's ``Depths_raw``), read in place of
            ``depth`` / ``mask`` where the depth file exists: every ``raw_step``-th pixel, centre-cropped to the
            image size (1200x1600 -> 600x800 -> 512x640, as the public CasMVSNet loader).
        raw_step: the subsampling of ``depth_raw``.
        depth_optional: ground truth is returned only when every scene has the folder of ``depth``.
        intrinsic_scale: factor on the first two rows of the cam files' K (DTU training: 4, the cams are for
            the quarter-resolution depth maps).
        cam_depth_range: ground truth outside the reference cam's ``[depth_min, depth_max]`` is masked out
            (where the cam file gives ``depth_max``).
        per_light: one item per (light, reference view); the dataset gives the lights.
        expects: what the tree holds, for error messages.

    Examples:
        >>> DTU_TRAIN.path(Path("dtu"), DTU_TRAIN.images[0], Sample("scan3", 0, (1, 2), light=6)).as_posix()
        'dtu/Rectified/scan3_train/rect_001_6_r5000.png'
        >>> DTU_TRAIN.scene_name("scan3_train"), FOLDER.scene_name("scan3_train")
        ('scan3', 'scan3_train')
    """

    scene_dir: str
    pair: str
    images: tuple[str, ...]
    cam: str
    expects: str
    scene_glob: str = "*"
    scene_marker: str | None = None
    depth: str | None = None
    mask: str | None = None
    depth_raw: str | None = None
    mask_raw: str | None = None
    raw_step: int = 1
    depth_optional: bool = False
    intrinsic_scale: float = 1.0
    cam_depth_range: bool = False
    per_light: bool = False

    def scene_name(self, name: str) -> str:
        """``name`` without the suffix of `scene_dir`'s last component (``"scan1_train"`` -> ``"scan1"``)."""
        suffix = Path(self.scene_dir).name.split("{scene}", 1)[1]
        return name[: -len(suffix)] if suffix and name.endswith(suffix) else name

    def scene_path(self, root: Path, scene: str) -> Path:
        return root / self.scene_dir.format(scene=self.scene_name(scene))

    def discover(self, root: Path) -> list[str]:
        """The scene names found in ``root``, in natural order of their folders; hidden folders (``.name``, such as
        a conversion's work folder) are not scenes."""
        found = sorted_dirs(root, self.scene_dir.format(scene=self.scene_glob))
        return [self.scene_name(p.name) for p in found if not p.name.startswith(".")
                and (self.scene_marker is None or (p / self.scene_marker).is_dir())]

    def pair_path(self, root: Path, scene: str) -> Path:
        return root / self.pair.format(scene=self.scene_name(scene))

    def has_depth_folder(self, root: Path, scene: str) -> bool:
        if self.depth is None:
            return False
        return self.path(root, self.depth, Sample(self.scene_name(scene), 0, ())).parent.is_dir()

    def path(self, root: Path, template: str, sample: Sample, vid: int | None = None) -> Path:
        """``template`` for view ``vid`` (default: the reference view) of ``sample``."""
        vid = sample.ref if vid is None else vid
        return root / template.format(scene=sample.scene, vid=vid, vid1=vid + 1, light=sample.light)

    def image_path(self, root: Path, sample: Sample, vid: int) -> Path:
        """The image of view ``vid``. Raises FileNotFoundError naming every candidate when none of several exists."""
        paths = [self.path(root, t, sample, vid) for t in self.images]
        if len(paths) == 1:
            return paths[0]  # read_image names it when it is missing
        for p in paths:
            if p.is_file():
                return p
        raise FileNotFoundError(f"missing image: {paths[0]} (nor {', '.join(p.name for p in paths[1:])})")


FOLDER = FileLayout(
    scene_dir="{scene}",
    scene_marker="images",
    pair="{scene}/pair.txt",
    images=("{scene}/images/{vid:08d}.jpg", "{scene}/images/{vid:08d}.png"),
    cam="{scene}/cams/{vid:08d}_cam.txt",
    depth="{scene}/depths/{vid:08d}.pfm",
    depth_optional=True,
    expects="root/SCENE/images/{vid:08}.jpg|png, root/SCENE/cams/{vid:08}_cam.txt, root/SCENE/pair.txt",
)

DTU_TEST = replace(
    FOLDER,
    scene_glob="scan*",
    scene_marker=None,
    expects="root/scanN/images/{vid:08}.jpg, root/scanN/cams/{vid:08}_cam.txt, root/scanN/pair.txt",
)

DTU_TRAIN = FileLayout(
    scene_dir="Rectified/{scene}_train",
    scene_glob="scan*",
    pair="Cameras/pair.txt",
    images=("Rectified/{scene}_train/rect_{vid1:03d}_{light}_r5000.png",),
    cam="Cameras/train/{vid:08d}_cam.txt",
    depth="Depths/{scene}_train/depth_map_{vid:04d}.pfm",
    mask="Depths/{scene}_train/depth_visual_{vid:04d}.png",
    depth_raw="Depths_raw/{scene}/depth_map_{vid:04d}.pfm",
    mask_raw="Depths_raw/{scene}/depth_visual_{vid:04d}.png",
    raw_step=2,
    intrinsic_scale=4.0,
    per_light=True,
    expects=("root/Cameras/train/{vid:08}_cam.txt, root/Cameras/pair.txt, "
             "root/Rectified/scanN_train/rect_{vid+1:03}_{light}_r5000.png, "
             "root/Depths/scanN_train/depth_map_{vid:04}.pfm"),
)

BLENDEDMVS = FileLayout(
    scene_dir="{scene}",
    scene_marker="blended_images",
    pair="{scene}/cams/pair.txt",
    images=("{scene}/blended_images/{vid:08d}.jpg",),
    cam="{scene}/cams/{vid:08d}_cam.txt",
    depth="{scene}/rendered_depth_maps/{vid:08d}.pfm",
    cam_depth_range=True,
    expects=("root/SCENE/blended_images/{vid:08}.jpg, root/SCENE/cams/{vid:08}_cam.txt, root/SCENE/cams/pair.txt, "
             "root/SCENE/rendered_depth_maps/{vid:08}.pfm"),
)
