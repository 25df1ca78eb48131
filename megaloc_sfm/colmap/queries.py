"""Query intrinsics: from an hloc query list, EXIF, or the reference camera of the same size."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from ..errors import UserError

logger = logging.getLogger(__name__)

DEFAULT_FOCAL_FACTOR = 1.2  # COLMAP's guess: focal = 1.2 x the long side


class QueryListError(UserError, ValueError):
    """A malformed hloc query list."""


@dataclass
class ListedCamera:
    """One line of an hloc query list: ``name MODEL W H params...``."""

    model: str
    width: int
    height: int
    params: list[float]


@dataclass
class QueryCamera:
    """The camera a query is localized with, and where its intrinsics came from."""

    camera: pycolmap.Camera
    source: str  # "list", "exif", "reference camera N" or "default"
    estimate_focal: bool  # let RANSAC estimate the focal length (no prior at all)
    refine_focal: bool  # a guess: refine focal (and with refine_extra_params distortion)


def find_queries(
    queries: Path, query_images: Path | None = None
) -> tuple[Path, list[str], dict[str, ListedCamera]]:
    """``(image folder, query names, listed cameras)`` for ``--queries``.

    ``queries`` is a folder of images (searched recursively), one image file (a
    single query), or an hloc query list whose names are relative to
    ``query_images`` (default: the list's folder). A list is checked in full
    before any work: every named image exists and has the size the list gives. Listed
    names are made relative to that folder as ``megaloc-extract --image-list`` makes them
    (``./a.jpg`` is ``a.jpg``): the names of the descriptors and of the returned cameras.
    """
    from ..io.images import IMAGE_EXTENSIONS, list_images, relative_name
    from ..io.pairs import GLOB_CHARS, list_files

    queries = Path(queries)
    if queries.is_dir():
        if query_images is not None:
            raise QueryListError(
                f"--queries {queries} is a folder of images: --query-images goes with a query "
                "list only"
            )
        return queries, list_images(queries), {}
    if not queries.is_file() and not GLOB_CHARS & set(queries.name):
        raise QueryListError(
            f"--queries {queries} not found: give a folder of images, one image, or an hloc "
            "query list (a pattern such as queries/*_queries_with_intrinsics.txt reads every "
            "list it matches, as hloc does)"
        )
    if queries.suffix.lower() in IMAGE_EXTENSIONS:
        if query_images is not None:
            raise QueryListError(
                f"--queries {queries} is one image: --query-images goes with a query list only"
            )
        return queries.parent, [queries.name], {}
    qdir = Path(query_images) if query_images else queries.parent
    qlist: dict[str, ListedCamera] = {}
    for f in list_files(queries, "query list"):
        for raw, cam in read_query_list(f).items():
            name = relative_name(raw, qdir, str(f))
            if name in qlist and qlist[name] != cam:
                raise QueryListError(f"{f} gives {raw} other intrinsics than an earlier line")
            qlist[name] = cam
    names = list(qlist)
    list_images(qdir, names)  # checks the listed files exist
    check_listed_sizes(qdir, qlist, queries)
    return qdir, names, qlist


def check_listed_sizes(qdir: Path, qlist: dict[str, ListedCamera], where: Path) -> None:
    """Refuse (listing them) queries whose image is not the WIDTH x HEIGHT their line gives."""
    from ..io.images import open_header

    wrong = []
    for name, cam in qlist.items():
        try:
            with open_header(qdir / name) as im:  # the header only, of an image of any size
                size = im.size
        except OSError:
            continue  # an unreadable image is reported by the descriptor stage
        if size != (cam.width, cam.height):
            wrong.append(f"{name} ({cam.width}x{cam.height} listed, {size[0]}x{size[1]} image)")
    if wrong:
        more = f" ... ({len(wrong) - 5} more)" if len(wrong) > 5 else ""
        raise QueryListError(
            f"{len(wrong)} query(ies) of {where} are not the size the list gives: "
            f"{', '.join(wrong[:5])}{more}; correct WIDTH HEIGHT (and the intrinsics) in the list"
        )


def read_query_list(path: Path) -> dict[str, ListedCamera]:
    """Read ``name MODEL W H params...`` lines (hloc's query list with intrinsics)."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")  # a BOM is no name
    except UnicodeDecodeError:
        raise QueryListError(
            f"--queries {path} is neither a folder, an image nor a text query list; give a "
            "folder of images, one image, or an hloc list 'name MODEL W H params...'"
        ) from None
    out: dict[str, ListedCamera] = {}
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{path}:{i}"
        if len(parts) < 5:
            raise QueryListError(
                f"{where}: expected 'name MODEL WIDTH HEIGHT params...', got {line!r}"
            )
        name, model = parts[0], parts[1]
        try:
            width, height = int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except ValueError as err:
            raise QueryListError(
                f"{where}: width, height and params must be numbers ({err})"
            ) from None
        cam = _make_camera(model, width, height, params, where)
        if not cam.verify_params():
            raise QueryListError(
                f"{where}: camera model {model} takes {len(cam.params_info.split(','))} params "
                f"({cam.params_info}); got {len(params)}"
            )
        out[name] = ListedCamera(model, width, height, params)
    if not out:
        raise QueryListError(f"the query list {path} names no query")
    return out


def _make_camera(
    model: str, width: int, height: int, params: list[float], where: str
) -> pycolmap.Camera:
    known = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
    if model not in known:
        raise QueryListError(
            f"{where}: unknown camera model {model!r}; COLMAP's models are {', '.join(known)}"
        )
    try:
        return pycolmap.Camera(model=model, width=width, height=height, params=params)
    except Exception as err:  # pycolmap raises plain exceptions
        raise QueryListError(f"{where}: cannot make a {model} camera: {err}") from None


def camera_for_query(
    path: Path,
    width: int,
    height: int,
    listed: ListedCamera | None,
    reference: pycolmap.Reconstruction,
) -> QueryCamera:
    """Intrinsics for one query image of ``width`` x ``height`` pixels.

    In order: the query list (used as given); the EXIF focal length (a
    SIMPLE_RADIAL camera, principal point at the centre); a reference camera of
    the same size; COLMAP's default focal (1.2 x long side). Except for the
    list, the focal length is refined with the pose.
    """
    if listed is not None:
        if (listed.width, listed.height) != (width, height):
            raise QueryListError(
                f"query {path.name}: the list says {listed.width}x{listed.height} but the image "
                f"is {width}x{height}"
            )
        cam = _make_camera(listed.model, width, height, listed.params, str(path))
        return QueryCamera(cam, "list", estimate_focal=False, refine_focal=False)
    cx, cy = width / 2.0, height / 2.0
    focal = None
    try:
        from ..io.exif import read_focal_px

        focal = read_focal_px(path, width, height)
    except ImportError:  # the EXIF reader is optional here
        focal = None
    except Exception as err:  # unreadable EXIF is no reason to skip the query
        logger.debug("no EXIF focal for %s: %s", path, err)
    if focal:
        cam = pycolmap.Camera(
            model="SIMPLE_RADIAL", width=width, height=height, params=[float(focal), cx, cy, 0.0]
        )
        return QueryCamera(cam, "exif", estimate_focal=False, refine_focal=True)
    for cid, ref in sorted(reference.cameras.items()):
        if (ref.width, ref.height) == (width, height):
            cam = pycolmap.Camera(
                model=ref.model_name, width=width, height=height, params=list(ref.params)
            )
            return QueryCamera(
                cam, f"reference camera {cid}", estimate_focal=False, refine_focal=True
            )
    f = DEFAULT_FOCAL_FACTOR * max(width, height)
    cam = pycolmap.Camera(
        model="SIMPLE_RADIAL", width=width, height=height, params=[f, cx, cy, 0.0]
    )
    return QueryCamera(cam, "default", estimate_focal=True, refine_focal=True)
