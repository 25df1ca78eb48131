"""megaloc-sfm: descriptors -> pairs -> SIFT -> matching -> mapping, each stage resumable.

Every stage writes its outputs into one folder and records an input
fingerprint in ``stages.json``; a rerun skips the stages whose outputs exist
and whose inputs and settings are unchanged. A stage is recorded as started
(with the files it writes) before it writes them, so a rerun after an
interruption redoes it. Files in the folder that no earlier run recorded are
never replaced unless ``overwrite`` is set; every stage's files are checked
before anything is written. From its first write to its end a run holds the
folder's lock (:mod:`.folder_lock`): one run per outputs folder.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pycolmap

from ..config import ConfigError, merge_conf, save_yaml
from . import features, matching, reconstruction
from .checks import writable_folder
from .descriptors_stage import descriptors_stage, stage_weights
from .folder_lock import LOCK_NAME, hold_outputs
from .retrieval_stages import file_pairs, megaloc_pairs
from .runner import RUN_RECORD, ColmapLog, OutputExistsError, PycolmapStderr, Runner
from .sfm_conf import RETRIEVALS, check_conf, default_conf, mapping_settings, pairs_name
from .sfm_summary import DATABASE_NAME, PLOT_NAME, SFM_NAME, SUMMARY_NAME, finish
from .state import STATE_NAME, file_signature, fingerprint

__all__ = [
    "RETRIEVALS",
    "OutputExistsError",
    "check_conf",
    "default_conf",
    "main",
    "pairs_name",
    "scan_images",
]

logger = logging.getLogger(__name__)

DESCRIPTORS_NAME = "global-feats-megaloc.h5"
CONFIG_NAME = "config.yaml"
WORK_NAME = "mapper-work"
RUN_FILES = (CONFIG_NAME, SUMMARY_NAME, PLOT_NAME)  # the files of the run as a whole

# the settings each retrieval reads (a change of another leaves its pairs as they are); a file
# is keyed on its signature, like the descriptors
PAIR_KEYS = {
    "megaloc": ("num_pairs", "pairs"),
    "sequential": ("sequential_overlap",),
    "exhaustive": (),
    "file": (),
}

# settings that change how fast a stage runs, not what it writes: no rerun when they change
_SPEED_ONLY = ("num_threads", "device")


def stage_settings(conf: Mapping[str, Any]) -> dict[str, Any]:
    """A stage's settings less those that change only its speed (threads, device)."""
    return {k: v for k, v in conf.items() if k not in _SPEED_ONLY}


def images_key(image_dir: Path, names: Sequence[str]) -> list[Any]:
    """What a stage that reads ``names`` is keyed on: each file's size, mtime and name."""
    return [[*file_signature(image_dir / n), n] for n in names]


def scan_images(
    images: Path, outputs: Path, image_list: Path | Sequence[str] | None = None
) -> list[str]:
    """The images to reconstruct: ``image_list``, else every image under ``images``.

    A scan leaves out what lies in ``outputs`` when that folder is inside
    ``images``, in any other megaloc-sfm outputs folder there (one holding a
    ``stages.json``), and this pipeline's own pictures and models wherever they
    are, so that a run never takes outputs (``sfm-topdown.png``) for photos.
    The log names the folders left out.
    """
    from ..io.images import ImageListError, list_images

    names = list_images(images, image_list)
    if image_list is not None:
        return names
    where = _outputs_finder(images, outputs)
    left = {n: f for n in names if (f := where(n)) is not None}
    if not left:
        return names
    folders = sorted(set(left.values()))
    shown = ", ".join(folders[:5])
    logger.info(
        "leaving %d file(s) in megaloc-sfm outputs folder(s) %s%s out of the images: %s",
        len(left),
        shown,
        f" ... ({len(folders) - 5} more)" if len(folders) > 5 else "",
        ", ".join(list(left)[:5]) + (" ..." if len(left) > 5 else ""),
    )
    kept = [n for n in names if n not in left]
    if not kept:
        raise ImageListError(
            f"every image found in {images} lies in a megaloc-sfm outputs folder ({shown}); "
            "give the photos' folder as --images and another --outputs"
        )
    return kept


def _outputs_finder(images: Path, outputs: Path) -> Callable[[str], str | None]:
    """A function from an image name to the outputs folder it lies in, as the log names it.

    None for a photo; a folder inside ``images``, or ``outputs`` itself for one
    of its files reached through a link.
    """
    out, root = Path(os.path.realpath(outputs)), Path(os.path.realpath(images))
    inside = out != root and out.is_relative_to(root)
    own = [out / PLOT_NAME, out / SFM_NAME, out / WORK_NAME]
    runs: dict[str, bool] = {}  # sub-folder -> holds a megaloc-sfm run (stages.json, lock)

    def run_folder(name: str) -> str | None:
        parts = name.split("/")[:-1]
        for i in range(1, len(parts) + 1):
            sub = "/".join(parts[:i])
            if sub not in runs:
                runs[sub] = any((images / sub / f).is_file() for f in (STATE_NAME, LOCK_NAME))
            if runs[sub]:
                return sub
        return None

    def where(name: str) -> str | None:
        real = Path(os.path.realpath(images / name))
        if inside and real.is_relative_to(out):
            return str(images / out.relative_to(root))
        if any(real.is_relative_to(p) for p in own):  # reached through a link
            return str(outputs)
        sub = run_folder(name)
        return None if sub is None else str(images / sub)

    return where


def main(
    conf: Mapping[str, Any] | None,
    images: Path,
    outputs: Path,
    *,
    image_list: Path | Sequence[str] | None = None,
    weights: str | Path | None = None,
    model: Any | None = None,
    overwrite: bool = False,
    verbose: bool = False,
) -> Path:
    """Build a model of ``images`` in ``outputs``; returns ``outputs / "sfm"``.

    Everything is checked before anything is written; then the run holds the
    folder's lock (:mod:`.folder_lock`) to its end, so that a second run on the
    same folder is refused instead of rebuilding the database under the first.

    pycolmap's messages go to the ``pycolmap-<time>.<pid>`` log in ``outputs`` and, with
    ``verbose``, to stderr too (without, stderr gets none of them, but for an error of the
    checks before the log opens); its ``pycolmap.logging.alsologtostderr`` and
    ``stderrthreshold`` are as they were when this returns or raises.

    Raises:
        MappingError: no model, or fewer than ``min_registered`` images
            registered (everything built so far is kept, summary included).
        FeatureError: images of a format pycolmap cannot read (WebP with pycolmap 4.2.1),
            named before anything is written.
        WeightsError: MegaLoc weights not found (retrieval ``megaloc`` only).
        FolderBusyError: another megaloc-sfm writes ``outputs`` (or a
            megaloc-localize reads its model).
    """
    with PycolmapStderr(verbose):
        return _main(conf, Path(images), Path(outputs), image_list, weights, model, overwrite,
                     verbose)  # fmt: skip


def _main(
    conf: Mapping[str, Any] | None,
    images: Path,
    outputs: Path,
    image_list: Path | Sequence[str] | None,
    weights: str | Path | None,
    model: Any | None,
    overwrite: bool,
    verbose: bool,
) -> Path:
    """:func:`main`'s work, pycolmap's stderr set."""
    conf = merge_conf(default_conf, conf)
    check_conf(conf)
    if conf["pairs_file"] is not None:  # saved absolute: config.yaml reruns from anywhere
        conf["pairs_file"] = str(Path(conf["pairs_file"]).absolute())
    writable_folder(outputs, "--outputs")
    names = scan_images(images, outputs, image_list)
    features.check_decodable(images, names)  # a WebP would fail SIFT after the descriptors
    checked = _check(conf, images, outputs, names, weights, model, overwrite)
    outputs.mkdir(parents=True, exist_ok=True)
    with hold_outputs(outputs):
        if checked.run.state.changed():  # a run that just ended wrote the folder: check again
            logger.info("%s changed while this run checked it: checking again", outputs)
            checked = _check(conf, images, outputs, names, weights, model, overwrite)
        # the log: started by the first pycolmap stage that runs, if any
        with ColmapLog(outputs, verbose) as log:
            return _stages(conf, images, outputs, names, checked, weights, model, log)


@dataclass
class _Checked:
    """What the checks (which write nothing) found: the stages' record and the weights."""

    run: Runner
    replaced: list[Path]  # files no run recorded, that --overwrite replaces
    img_key: list[Any]
    ident: str | None  # SHA-256 of the weights this run would use (None: unknown)
    known: dict[str, Any] | None  # the weights' hash note to record


def _check(
    conf: Mapping[str, Any],
    images: Path,
    outputs: Path,
    names: Sequence[str],
    weights: str | Path | None,
    model: Any | None,
    overwrite: bool,
) -> _Checked:
    """Every stage's files and the weights, checked before anything is written."""
    desc_path = outputs / DESCRIPTORS_NAME
    run = Runner(outputs, overwrite)
    writer = run.state.writer()
    if writer not in (None, "megaloc-sfm") and not overwrite:
        raise OutputExistsError(
            f"--outputs {outputs} holds a {writer} run (its {STATE_NAME}), which megaloc-sfm "
            "would build again from scratch: choose another --outputs, or pass --overwrite"
        )
    plan: dict[str, list[Path]] = {
        RUN_RECORD: [outputs / n for n in RUN_FILES],
        "descriptors": [desc_path] if conf["retrieval"] == "megaloc" else [],
        "pairs": [outputs / pairs_name(conf)],
        "features": [outputs / DATABASE_NAME],
        "mapping": [outputs / SFM_NAME, outputs / WORK_NAME],
    }
    replaced = run.check_foreign(plan)
    img_key = images_key(images, names)
    ident, known = (None, None)
    if conf["retrieval"] == "file":  # its names, before anything is written
        given = Path(conf["pairs_file"])
        if given.resolve() == (outputs / pairs_name(conf)).resolve():
            raise ConfigError(
                f"option 'pairs_file' is {given}, the copy this pipeline writes of the pairs "
                "file it is given; give the pairs file you made (megaloc-pairs, hloc, COLMAP)"
            )
        file_pairs(given, names)
    if conf["retrieval"] == "megaloc":  # missing weights: exit status 2 before anything is written
        stale = desc_path in replaced
        ident, known = stage_weights(
            run, conf["descriptors"], desc_path, images, names, img_key, stale, weights, model
        )
    return _Checked(run, replaced, img_key, ident, known)


def _stages(
    conf: Mapping[str, Any],
    images: Path,
    outputs: Path,
    names: Sequence[str],
    checked: _Checked,
    weights: str | Path | None,
    model: Any | None,
    log: ColmapLog,
) -> Path:
    """Run (or skip) every stage, the folder locked and checked."""
    run, retrieval = checked.run, conf["retrieval"]
    desc_path = outputs / DESCRIPTORS_NAME
    pairs_path = outputs / pairs_name(conf)
    database = outputs / DATABASE_NAME
    sfm_dir = outputs / SFM_NAME
    work = outputs / WORK_NAME
    run.state.clear_leftovers()
    run.state.start(RUN_RECORD, [outputs / n for n in RUN_FILES])
    run.state.drop_other_writer("megaloc-sfm")  # --overwrite: another command's folder
    if checked.known:
        run.state.set_note("weights", checked.known)
    save_yaml(conf, outputs / CONFIG_NAME)

    # 1. global descriptors (megaloc retrieval only), keyed on the weights' SHA-256
    if retrieval == "megaloc":
        descriptors_stage(run, conf["descriptors"], images, names, desc_path, checked.img_key,
                          checked.ident, desc_path in checked.replaced, weights=weights,
                          model=model)  # fmt: skip

    # 2. pairs
    pair_conf = {k: conf[k] for k in ("retrieval", *PAIR_KEYS[retrieval])}  # what it reads
    pair_files = {"megaloc": [desc_path], "file": [Path(str(conf["pairs_file"]))]}
    pair_inputs = pair_files.get(retrieval, [])
    pairs_key = fingerprint({"p": pair_conf, "names": names}, pair_inputs)
    # folders made before the key held only what the retrieval reads: their record stands,
    # so that an unchanged run matches nothing again
    legacy = {k: conf[k] for k in ("retrieval", "num_pairs", "sequential_overlap", "pairs")}
    legacy_key = fingerprint({"p": legacy, "names": names}, pair_inputs)
    if retrieval != "file" and run.state.is_done("pairs", legacy_key, [pairs_path]):
        pairs_key = legacy_key

    def make_pairs() -> dict[str, Any]:
        if retrieval == "megaloc":
            megaloc_pairs(conf["pairs"], desc_path, names, int(conf["num_pairs"]), pairs_path)
            return {"pairs": len(matching.unique_pairs(matching.read_pairs(pairs_path)))}
        if retrieval == "file":
            pairs = file_pairs(Path(conf["pairs_file"]), names)
        elif retrieval == "exhaustive":
            pairs = matching.exhaustive_pairs(names)
        else:
            pairs = matching.sequential_pairs(names, int(conf["sequential_overlap"]))
        matching.write_pairs(pairs_path, pairs)
        return {"pairs": len(pairs)}

    pair_info = run.stage("pairs", pairs_key, [pairs_path], make_pairs)

    # 3. SIFT features into the database (a partial one of an interrupted run is redone),
    # refused first when the disk cannot hold it (pycolmap aborts when it fills)
    feat_key = fingerprint({"f": stage_settings(conf["features"]), "img": checked.img_key})

    def make_features() -> dict[str, Any]:
        run.state.forget("matching")  # its matches go with the old database
        pairs = int(pair_info.get("pairs") or 0)
        features.hint_exif(conf["features"], images, names)
        features.rebuild_database(conf["features"], images, database, names, pairs,
                                  features.max_matches(conf["matching"]),
                                  check_room=bool(conf["check_disk_space"]))  # fmt: skip
        return {"images": len(names)}

    run.stage("features", feat_key, [database], log.wrap(make_features))

    # 4. matching of exactly those pairs, with geometric verification; done only when every
    # listed pair is in the database (a redo clears what an interrupted run left)
    match_key = fingerprint({"m": stage_settings(conf["matching"]), "f": feat_key}, [pairs_path])

    def make_matches() -> dict[str, Any]:
        with pycolmap.Database.open(database) as db:
            db.clear_matches()
            db.clear_two_view_geometries()
        return matching.match_database(conf["matching"], database, pairs_path)

    match_info = run.stage("matching", match_key, [database], log.wrap(make_matches), owns=[])

    # 5. mapping (keyed on the options of the mapper in use only)
    map_key = fingerprint({"m": mapping_settings(conf["mapping"]), "k": match_key})

    def make_models() -> dict[str, Any]:
        shutil.rmtree(work, ignore_errors=True)  # what an interrupted run left
        models, attempts = reconstruction.map_with_retries(
            conf["mapping"], database, images, work, len(names)
        )
        counts = reconstruction.save_models(models, sfm_dir)  # none: stale files removed
        shutil.rmtree(work, ignore_errors=True)
        return {"models": counts, "attempts": attempts}

    map_info = run.stage("mapping", map_key, [sfm_dir], log.wrap(make_models), owns=[sfm_dir, work])
    return finish(conf, run, names, outputs, pair_info, match_info, map_info)
