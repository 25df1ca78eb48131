"""SIFT features with pycolmap: into a COLMAP database (mapping) or as arrays (queries).

A database is rebuilt only once its disk is known to hold it (:func:`rebuild_database`);
queries take the reference run's SIFT settings (:func:`reference_features`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..config import ConfigError
from ..errors import UserError
from ..io.space import check_free_space
from .exif_cameras import import_by_exif, largest_exif_group
from .options import camera_mode, extraction_options, matching_options, reader_options

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "max_image_size": 1600,  # long side SIFT sees, px (-1: full size)
    # single | per_folder | per_image | auto (pycolmap's default: one camera per image) |
    # exif (one camera per EXIF camera, zoom and size; per image without EXIF focal length)
    "camera_mode": "auto",
    "camera_model": "SIMPLE_RADIAL",
    "device": "auto",  # auto | cpu | cuda
    "num_threads": -1,
    # any pycolmap.FeatureExtractionOptions key, e.g. {sift: {max_num_features: 4096}}
    "extraction": {},
    "reader": {},  # any pycolmap.ImageReaderOptions key, e.g. {camera_params: "..."}
}


# What a COLMAP database holds, for the free-space check before SIFT (pycolmap aborts the
# process, a C++ stack trace, when SQLite finds the disk full)
KEYPOINT_BYTES = 24  # 6 float32 a keypoint: x, y and its affine shape
DESCRIPTOR_BYTES = 128  # uint8 SIFT
EXTRA_ORIENTATIONS = 4  # keypoints with a 2nd orientation go past max_num_features: 1/4 more
IMAGE_ROW_BYTES = 4096  # an image's and its camera's rows
MATCHED_SHARE = 8  # matches a pair keeps, as a share of the features (1/5 at most, ~1/10 seen)
MATCH_BYTES = 16  # two uint32 indices, as a match and as a verified (inlier) match
PAIR_ROW_BYTES = 1024  # a pair's rows: F, E, H, the relative pose
MARGIN_SHARE = 20  # 5 % on top, for SQLite's pages and journal


class FeatureError(UserError):
    """SIFT extraction that could not run or gave nothing."""


def device(name: str, option: str = "features.device") -> pycolmap.Device:
    """``auto``, ``cpu`` or ``cuda`` as a pycolmap.Device (ConfigError naming ``option``)."""
    key = str(name).lower()
    if key not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"option '{option}' must be auto, cpu or cuda; got {name!r}")
    if key == "cuda" and not pycolmap.has_cuda:
        raise ConfigError(
            f"option '{option}' is cuda, but this pycolmap was built without CUDA (the PyPI "
            "wheels are CPU-only): use auto or cpu, or a pycolmap built with CUDA"
        )
    return getattr(pycolmap.Device, key)


def database_bytes(num_images: int, num_pairs: int, max_features: int, max_matches: int) -> int:
    """A generous estimate of the size of a database of ``num_images`` images' SIFT (up to
    ``max_features`` each) and the matches of ``num_pairs`` pairs (up to ``max_matches``)."""
    features = max_features + max_features // EXTRA_ORIENTATIONS
    per_image = features * (KEYPOINT_BYTES + DESCRIPTOR_BYTES) + IMAGE_ROW_BYTES
    per_pair = min(max_matches, max_features // MATCHED_SHARE) * MATCH_BYTES + PAIR_ROW_BYTES
    raw = num_images * per_image + num_pairs * per_pair
    return raw + raw // MARGIN_SHARE


FEATURES_PER_PIXEL = 0.032  # SIFT keypoints per pixel of a square image of the size, at most


def features_bound(cap: int, max_image_size: int | None) -> int:
    """The features an image can give: ``cap``, or fewer for small images (at most
    FEATURES_PER_PIXEL times the square of ``max_image_size``; -1 or None: full size)."""
    if max_image_size is None or int(max_image_size) <= 0:
        return cap
    return min(cap, max(1024, int(FEATURES_PER_PIXEL * int(max_image_size) ** 2)))


def max_matches(matching: Mapping[str, Any]) -> int:
    """``max_num_matches`` of megaloc-sfm's ``matching`` settings (pycolmap's unless set)."""
    return int(matching_options(-1, matching.get("matching")).max_num_matches)


def check_database_room(
    conf: Mapping[str, Any],
    database: Path,
    num_images: int,
    num_pairs: int,
    matches: int,
    copied: int = 0,
) -> None:
    """Refuse (NoSpaceError, one line) a database that its folder's disk cannot hold.

    The files of ``database`` that exist count as free: the rebuild deletes them first.
    ``copied``: the bytes of a database that is copied first and then added to.
    """
    opts = extraction_options(conf["max_image_size"], conf["num_threads"], conf["extraction"])
    cap = int(opts.sift.max_num_features)
    need = copied + database_bytes(
        num_images, num_pairs, features_bound(cap, conf["max_image_size"]), matches
    )
    old = [Path(f"{database}{suffix}") for suffix in ("", "-wal", "-shm")]
    freed = sum(p.stat().st_size for p in old if p.is_file())
    what = (
        f"the COLMAP database {database.name}{' copied, with' if copied else ' of'} "
        f"{num_images}{' more' if copied else ''} images' SIFT (up to {cap} "
        f"features each) and the matches of {num_pairs} pairs (an upper estimate; "
        "--set check_disk_space=false runs anyway)"
    )
    check_free_space(database.parent, need - freed, what)


def rebuild_database(
    conf: Mapping[str, Any],
    image_dir: Path,
    database: Path,
    names: Sequence[str],
    num_pairs: int,
    matches: int,
    check_room: bool = True,
) -> Path:
    """``database`` made anew with the SIFT of ``names``, once the disk is known to hold it
    (with the matches of ``num_pairs`` pairs, up to ``matches`` each; ``check_room``: False
    skips that check)."""
    if check_room:
        check_database_room(conf, database, len(names), num_pairs, matches)
    for suffix in ("", "-wal", "-shm"):
        Path(f"{database}{suffix}").unlink(missing_ok=True)
    return extract_database(conf, image_dir, database, names)


def extract_database(
    conf: Mapping[str, Any], image_dir: Path, database: Path, names: Sequence[str]
) -> Path:
    """Extract SIFT for ``names`` (relative to ``image_dir``) into ``database``.

    Images already in the database keep their features (pycolmap skips them),
    so the caller deletes a stale database first. Cameras follow
    ``conf["camera_mode"]``: ``single`` shares one set of intrinsics, ``exif`` one per
    camera that took the photos (:mod:`.exif_cameras`).

    The images are registered in name order before any SIFT runs, so image ids
    follow ``names`` whatever the thread count (pycolmap's extraction alone numbers
    them in the order its threads finish, and COLMAP's mapper breaks ties by id).
    """
    opts = extraction_options(conf["max_image_size"], conf["num_threads"], conf["extraction"])
    reader = reader_options(conf["camera_model"], conf["reader"])
    check_shared_sizes(image_dir, names, str(conf["camera_mode"]).lower())
    database.parent.mkdir(parents=True, exist_ok=True)
    logger.info(
        "SIFT on %d images (max size %s, camera mode %s)",
        len(names),
        conf["max_image_size"],
        conf["camera_mode"],
    )
    mode = camera_mode(conf["camera_mode"])
    with pycolmap.Database.open(database):
        pass  # creates the file and its tables if missing
    if str(conf["camera_mode"]).lower() == "exif":

        def reader_for(camera: int | None) -> pycolmap.ImageReaderOptions:
            more = {} if camera is None else {"existing_camera_id": camera}
            return reader_options(conf["camera_model"], {**(conf["reader"] or {}), **more})

        import_by_exif(database, image_dir, names, reader_for)
    else:
        pycolmap.import_images(database, image_dir, mode, image_names=list(names), options=reader)
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=list(names),
        camera_mode=mode,
        reader_options=reader,
        extraction_options=opts,
        device=device(conf["device"]),
    )
    with pycolmap.Database.open(database) as db:
        got = {im.name: db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()}
    missing = [n for n in names if n not in got]
    if missing:
        shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise FeatureError(
            f"pycolmap could not read {len(missing)} image(s) in {image_dir}: {shown} "
            f"(see the pycolmap log in {database.parent}); convert them to JPEG or PNG, or "
            "leave them out with --image-list"
        )
    empty = [n for n, k in got.items() if k == 0]
    if empty:
        logger.warning("%d image(s) have no SIFT keypoints: %s", len(empty), ", ".join(empty[:5]))
    return database


def hint_exif(conf: Mapping[str, Any], image_dir: Path, names: Sequence[str]) -> None:
    """Say (log) when camera mode auto gives a camera each to images of which half or more
    come from one EXIF camera (megaloc-sfm's hint: camera mode exif would share one)."""
    if str(conf["camera_mode"]).lower() != "auto" or len(names) < 3:
        return
    many = largest_exif_group(image_dir, names)
    if 2 * many >= len(names):
        logger.info(
            "%d of the %d images come from one EXIF camera, and camera mode auto gives each "
            "a camera of its own: --camera-mode exif shares one (with a camera each, a "
            "walk's focal lengths drift, and its scale with them)",
            many,
            len(names),
        )


def check_shared_sizes(image_dir: Path, names: Sequence[str], mode: str) -> None:
    """Shared cameras (``single``, ``per_folder``) need images of one size per camera."""
    if mode not in ("single", "per_folder"):
        return
    sizes: dict[str, dict[tuple[int, int], str]] = {}
    for n in names:
        sizes.setdefault(camera_group(n, mode), {}).setdefault(image_size(image_dir / n), n)
    for group, found in sizes.items():
        if len(found) > 1:
            shown = ", ".join(f"{w}x{h} ({n})" for (w, h), n in list(found.items())[:3])
            where = "the images" if mode == "single" else f"folder {group!r}"
            raise FeatureError(
                f"camera_mode {mode} shares one camera, but {where} have {len(found)} sizes: "
                f"{shown}; use --camera-mode exif, per_image or auto"
            )


def camera_group(name: str, mode: str) -> str:
    """The group of images that share a camera in camera ``mode``: every image in
    ``single``, the images of one sub-folder in ``per_folder`` (``.`` for the top)."""
    if mode == "single":
        return ""
    return name.rsplit("/", 1)[0] if "/" in name else "."


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of ``path`` from its header, whatever its size (Pillow's
    decompression-bomb limit is lifted: nothing is decoded); FeatureError naming the file
    when it is no image Pillow knows."""
    from PIL import UnidentifiedImageError

    from ..io.images import open_header

    try:
        with open_header(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise FeatureError(
            f"cannot read the size of image {path} ({err}); replace it with a JPEG or PNG, "
            "or leave it out with --image-list"
        ) from None


# what pycolmap.Bitmap.read decodes, by file extension (probed once per process)
_DECODES: dict[str, bool] = {}


def pycolmap_decodes(suffix: str, sample: Path | None = None) -> bool:
    """Whether pycolmap reads images of the extension ``suffix`` (``.webp``).

    A tiny image of that format, written by Pillow, is read back with
    pycolmap.Bitmap.read, so that the answer follows the pycolmap installed (4.2.1
    reads no WebP); the answer is kept for the process. Where Pillow cannot write the
    format, the file ``sample`` is read instead (True without one).
    """
    import tempfile

    from PIL import Image

    key = suffix.lower()
    if key in _DECODES:
        return _DECODES[key]
    with tempfile.TemporaryDirectory(prefix="megaloc-probe-") as tmp:
        probe = Path(tmp) / f"probe{key}"
        try:
            Image.new("RGB", (16, 16), (90, 120, 150)).save(probe)
        except (KeyError, ValueError, OSError):  # no writer for it: a file of the user's
            return sample is None or _bitmap_reads(sample)
        _DECODES[key] = _bitmap_reads(probe)
    logger.debug("pycolmap %s %s images", "reads" if _DECODES[key] else "cannot read", key)
    return _DECODES[key]


def _bitmap_reads(path: Path) -> bool:
    bitmap = pycolmap.Bitmap.read(str(path), False)
    return bitmap is not None and not bitmap.is_empty


def check_decodable(image_dir: Path, names: Sequence[str], option: str = "--images") -> None:
    """Refuse, before any work, images of a format pycolmap cannot read (FeatureError naming
    them, by format)."""
    by_suffix: dict[str, list[str]] = {}
    for n in names:
        by_suffix.setdefault(Path(n).suffix.lower(), []).append(n)
    bad = {
        s: found for s, found in by_suffix.items() if not pycolmap_decodes(s, image_dir / found[0])
    }
    if not bad:
        return
    count = sum(len(found) for found in bad.values())
    listed = [n for found in bad.values() for n in found]
    shown = ", ".join(listed[:5]) + (f" and {count - 5} more" if count > 5 else "")
    raise FeatureError(
        f"pycolmap {pycolmap.__version__} cannot read {'/'.join(sorted(bad))} images, and "
        f"{count} of the images in {image_dir} ({option}) are: {shown}. Convert them to JPEG "
        f"or PNG (e.g. magick mogrify -format jpg *{min(bad)}), or leave them out with "
        "--image-list (megaloc-extract and megaloc-pairs read them: only pycolmap's SIFT "
        "cannot)"
    )


def extract_image(
    path: Path, conf: Mapping[str, Any], extractor: Any | None = None
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """SIFT of one image file, in the original image's pixel coordinates.

    Returns:
        ``(xy, descriptors, (width, height))``: keypoints float64 ``[N, 2]``
        (COLMAP convention, pixel centre at +0.5), descriptors uint8 ``[N, 128]``
        as COLMAP stores them, and the original size.
    """
    bitmap = pycolmap.Bitmap.read(str(path), False)
    if bitmap is None or bitmap.is_empty:
        if not pycolmap_decodes(path.suffix):
            raise FeatureError(
                f"pycolmap {pycolmap.__version__} cannot read {path.suffix.lower()} images "
                f"({path}): convert it to JPEG or PNG"
            )
        raise FeatureError(
            f"pycolmap cannot read image {path} (a damaged file, or a kind of "
            f"{path.suffix.lower()} it does not decode): convert it to JPEG or PNG"
        )
    width, height = bitmap.width, bitmap.height
    limit = int(conf["max_image_size"])
    scale = 1.0
    if 0 < limit < max(width, height):
        scale = limit / max(width, height)
        bitmap.rescale(max(1, round(width * scale)), max(1, round(height * scale)))
    if extractor is None:
        extractor = make_extractor(conf)
    keypoints, descriptors = extractor.extract(bitmap)
    xy = np.asarray(pycolmap.keypoints_to_matrix(keypoints), np.float64)[:, :2].reshape(-1, 2)
    if scale != 1.0:
        xy[:, 0] *= width / bitmap.width
        xy[:, 1] *= height / bitmap.height
    return xy, np.asarray(descriptors.data, np.uint8).reshape(-1, 128), (width, height)


def make_extractor(conf: Mapping[str, Any]) -> Any:
    """A reusable pycolmap SIFT extractor for :func:`extract_image`."""
    opts = extraction_options(conf["max_image_size"], conf["num_threads"], conf["extraction"])
    return pycolmap.FeatureExtractor.create(opts, device(conf["device"]))


def reference_features(reference: Path, feat: Mapping[str, Any]) -> dict[str, Any]:
    """The query SIFT settings: the reference megaloc-sfm run's (its config.yaml), ``feat`` on top.

    ``feat["max_image_size"]`` null (or "reference") takes the reference's (1600
    without a config.yaml); ``feat["extraction"]`` overrides are merged over the
    reference's own, key by key, so that the user's always win.
    """
    from ..config import deep_update, load_yaml
    from .checks import integer, pycolmap_check
    from .options import check_options

    out = dict(feat)
    cfg = reference.parent / "config.yaml"
    ref = load_yaml(cfg).get("features", {}) if cfg.is_file() else {}
    ref = ref if isinstance(ref, Mapping) else {}
    if out.get("max_image_size") in (None, "reference"):
        size = ref.get("max_image_size", 1600)
        out["max_image_size"] = integer(size, f"features.max_image_size in {cfg}", -1)
    ref_ext = ref.get("extraction") or {}
    check_options(pycolmap.FeatureExtractionOptions, ref_ext, f"features.extraction in {cfg}")
    out["extraction"] = deep_update(ref_ext, out.get("extraction") or {})
    opts = extraction_options(out["max_image_size"], out["num_threads"], out["extraction"])
    pycolmap_check(opts, "features.extraction (over the reference's)")
    return out
