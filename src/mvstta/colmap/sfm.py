"""Structure from motion on a folder of photos with pycolmap: features, matching, incremental mapping, in a work
folder that keeps each finished stage, so that a run stopped part way continues from the last one.

The work folder holds ``database.db`` (features, then matches), ``features.db`` (the database after feature
extraction, the start of a restarted matching), ``sparse/`` (the largest reconstruction) and ``sfm.json`` (the
options and the finished stages).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from ..data.io import PathLike, write_atomic

__all__ = ["MATCHERS", "SfMOptions", "photo_names", "reconstruct"]

#: how images are paired for matching; "auto": exhaustive up to `EXHAUSTIVE_UP_TO` photos, sequential above (as
#: COLMAP advises: exhaustive for up to a few hundred images, sequential for ordered captures, a vocabulary tree
#: for large unordered sets)
MATCHERS = ("auto", "exhaustive", "sequential", "vocabtree")
EXHAUSTIVE_UP_TO = 200
#: photo files read (case-insensitive)
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
STAGES = ("features", "matches", "mapping")


@dataclass(frozen=True)
class SfMOptions:
    """How the photos are reconstructed.

    Attributes:
        matcher: one of `MATCHERS`.
        camera_model: COLMAP's camera model for the photos (``SIMPLE_RADIAL``, COLMAP's default; ``PINHOLE``,
            ``OPENCV``, ...).
        camera_params: known intrinsics in COLMAP's order and pixel convention (the first pixel's centre at
            (0.5, 0.5)), one camera for every photo, kept fixed in mapping; ``None``: estimated.
        single_camera: one camera shared by every photo (one device, one zoom).
        vocab_tree: a vocabulary tree file for ``matcher="vocabtree"`` (COLMAP's own; not downloaded).
        seed: the random seed of matching and mapping.
    """

    matcher: str = "auto"
    camera_model: str = "SIMPLE_RADIAL"
    camera_params: tuple[float, ...] | None = None
    single_camera: bool = True
    vocab_tree: str | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        if self.matcher == "vocabtree" and not self.vocab_tree:
            raise ValueError("vocab_tree: matcher 'vocabtree' needs a vocabulary tree file")
        if self.vocab_tree and not Path(self.vocab_tree).is_file():
            raise FileNotFoundError(f"vocab_tree: vocabulary tree file not found: {self.vocab_tree}")

    def check_camera(self) -> None:
        """Raise ValueError where the camera model is unknown or the parameters do not fit it (COLMAP's check)."""
        import pycolmap

        try:
            model = pycolmap.CameraModelId.__members__[self.camera_model]
        except KeyError:
            raise ValueError(f"camera_model: unknown COLMAP camera model {self.camera_model!r}; choose from "
                             f"{', '.join(m for m in pycolmap.CameraModelId.__members__ if m != 'INVALID')}") from None
        if self.camera_params is not None:
            camera = pycolmap.Camera.create_from_model_id(1, model, 1.0, 100, 100)
            if len(self.camera_params) != len(camera.params):
                raise ValueError(f"camera_params: camera model {self.camera_model} takes {len(camera.params)} "
                                 f"parameters ({camera.params_info}), got {len(self.camera_params)}")


def photo_names(photos: Path) -> list[str]:
    """The photo files of a folder (and its sub-folders), relative to it, in sorted order."""
    return sorted(p.relative_to(photos).as_posix() for p in photos.rglob("*")
                  if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)


def reconstruct(photos: PathLike, work: PathLike, options: SfMOptions | None = None,
                log: Callable[[str], None] | None = None) -> Path:
    """Reconstruct the photos; returns the folder of the largest sparse model (``work/sparse``).

    Args:
        photos: the folder of photos.
        work: the work folder (made; a folder of an earlier run with the same options and photos continues).
        options: `SfMOptions` (``None``: the defaults).
        log: called with a line at each stage.

    Raises:
        FileNotFoundError: no photo in ``photos``.
        ValueError: the work folder was made with other options or photos; fewer than two photos registered.
    """
    import pycolmap

    options = options or SfMOptions()
    options.check_camera()
    log = log or (lambda line: None)
    photos, work = Path(photos), Path(work)
    names = photo_names(photos) if photos.is_dir() else []
    if len(names) < 2:
        raise FileNotFoundError(f"{photos}: {len(names)} photo(s) found ({', '.join(PHOTO_SUFFIXES)}); structure "
                                "from motion needs at least 2")
    state = _state(work, {"options": asdict(options), "photos": str(photos.resolve()), "names": names})
    pycolmap.set_random_seed(options.seed)
    device = pycolmap.Device.cpu if not pycolmap.has_cuda else pycolmap.Device.auto
    database = work / "database.db"
    if "features" not in state["done"]:
        log(f"features: {len(names)} photos (SIFT)")
        database.unlink(missing_ok=True)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = options.camera_model
        if options.camera_params is not None:
            reader.camera_params = ",".join(f"{v:.17g}" for v in options.camera_params)
        single = options.single_camera or options.camera_params is not None
        pycolmap.extract_features(database, photos, image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE if single else pycolmap.CameraMode.AUTO,
                                  reader_options=reader, device=device)
        shutil.copyfile(database, work / "features.db")
        _finish(work, state, "features")
    if "matches" not in state["done"]:
        matcher = options.matcher if options.matcher != "auto" else (
            "exhaustive" if len(names) <= EXHAUSTIVE_UP_TO else "sequential")
        log(f"matches: {matcher}")
        shutil.copyfile(work / "features.db", database)  # a stopped matching starts again from the features
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(database, device=device)
        elif matcher == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.loop_detection = False  # it needs a vocabulary tree
            pycolmap.match_sequential(database, pairing_options=pairing, device=device)
        else:
            pairing = pycolmap.VocabTreePairingOptions()
            pairing.vocab_tree_path = str(options.vocab_tree)
            pycolmap.match_vocabtree(database, pairing_options=pairing, device=device)
        _finish(work, state, "matches")
    sparse = work / "sparse"
    if "mapping" not in state["done"]:
        log("mapping: incremental")
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.random_seed = options.seed
        if options.camera_params is not None:  # known intrinsics stay as given
            mapping.ba_refine_focal_length = False
            mapping.ba_refine_principal_point = False
            mapping.ba_refine_extra_params = False
        models_dir = work / "models"
        shutil.rmtree(models_dir, ignore_errors=True)
        models_dir.mkdir()
        maps = pycolmap.incremental_mapping(database, photos, models_dir, options=mapping)
        if not maps:
            raise ValueError(f"{photos}: structure from motion registered no pair of photos (too little texture or "
                             "overlap, or photos of different scenes)")
        best = max(maps.values(), key=lambda r: r.num_reg_images())
        if best.num_reg_images() < 2:
            raise ValueError(f"{photos}: structure from motion registered {best.num_reg_images()} photo")
        tmp = work / "sparse.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        best.write(str(tmp))
        shutil.rmtree(sparse, ignore_errors=True)
        tmp.rename(sparse)
        shutil.rmtree(models_dir, ignore_errors=True)
        state["models"] = [r.num_reg_images() for r in maps.values()]
        _finish(work, state, "mapping")
    return sparse


def _state(work: Path, given: dict) -> dict:
    """The work folder's record (made where absent); refused where it was made with other options or photos."""
    path = work / "sfm.json"
    if path.is_file():
        state = json.loads(path.read_text())
        if {k: state.get(k) for k in given} != json.loads(json.dumps(given)):
            raise ValueError(f"{work} holds structure from motion with other options or photos; remove it (or give "
                             "--overwrite) to start anew")
        return state
    work.mkdir(parents=True, exist_ok=True)
    state = {**given, "done": []}
    write_atomic(path, json.dumps(state, indent=2).encode())
    return state


def _finish(work: Path, state: dict, stage: str) -> None:
    state["done"] = [s for s in STAGES if s in state["done"] or s == stage]
    write_atomic(work / "sfm.json", json.dumps(state, indent=2).encode())
