"""megaloc-sfm: descriptors -> pairs -> SIFT -> matching -> mapping, each stage resumable.

Every stage writes its outputs into one folder and records an input
fingerprint in ``stages.json``; a rerun skips the stages whose outputs exist
and whose inputs and settings are unchanged. A stage is recorded as started
(with the files it writes) before it writes them, so a rerun after an
interruption redoes it. Files in the folder that no earlier run recorded are
never replaced unless ``overwrite`` is set; every stage's files are checked
before anything is written.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pycolmap

from ..config import ConfigError, merge_conf, save_yaml
from ..errors import UserError
from . import features, matching, reconstruction
from .options import camera_mode, check_options
from .retrieval_stages import check_retrieval_conf, megaloc_descriptors, megaloc_pairs
from .state import StageState, file_signature, fingerprint

logger = logging.getLogger(__name__)

RETRIEVALS = ("megaloc", "exhaustive", "sequential")

default_conf: dict[str, Any] = {
    "retrieval": "megaloc",  # megaloc | exhaustive | sequential (baselines without retrieval)
    "num_pairs": 20,  # retrieved pairs per image (megaloc)
    "sequential_overlap": 10,  # neighbours in name order (sequential)
    "descriptors": {"preset": "megaloc", "conf": {}},  # megaloc_sfm.extract preset + overrides
    "pairs": {},  # overrides for megaloc_sfm.pairs' conf
    "features": features.default_conf,
    "matching": matching.default_conf,
    "mapping": reconstruction.default_conf,
    "min_registered": 2,
}

DESCRIPTORS_NAME = "global-feats-megaloc.h5"
DATABASE_NAME = "database.db"
SFM_NAME = "sfm"
SUMMARY_NAME = "summary.json"
CONFIG_NAME = "config.yaml"
PLOT_NAME = "sfm-topdown.png"
LOG_PREFIX = "pycolmap-"
WORK_NAME = "mapper-work"
RUN_RECORD = "run"  # the stages.json entry that owns the files of the run as a whole


class OutputExistsError(UserError):
    """An output file that this pipeline did not write (or cannot vouch for)."""


def check_conf(conf: Mapping[str, Any]) -> None:
    """Check names and every pycolmap override before any work (ConfigError naming it)."""
    if conf["retrieval"] not in RETRIEVALS:
        raise ConfigError(
            f"option 'retrieval' must be one of {', '.join(RETRIEVALS)}; got {conf['retrieval']!r}"
        )
    if int(conf["num_pairs"]) < 1:
        raise ConfigError(f"option 'num_pairs' must be at least 1; got {conf['num_pairs']}")
    f, m, mp = conf["features"], conf["matching"], conf["mapping"]
    features.device(f["device"], "features.device")
    features.device(m["device"], "matching.device")
    if conf["retrieval"] == "megaloc":
        check_retrieval_conf(conf["descriptors"], conf["pairs"])
    camera_mode(f["camera_mode"])
    check_options(pycolmap.FeatureExtractionOptions, f["extraction"], "features.extraction")
    check_options(pycolmap.ImageReaderOptions, f["reader"], "features.reader")
    check_options(pycolmap.FeatureMatchingOptions, m["matching"], "matching.matching")
    check_options(pycolmap.TwoViewGeometryOptions, m["verification"], "matching.verification")
    if mp["mapper"] not in ("incremental", "global"):
        raise ConfigError(
            f"option 'mapping.mapper' must be incremental or global; got {mp['mapper']!r}"
        )
    check_options(pycolmap.IncrementalPipelineOptions, mp["incremental"], "mapping.incremental")
    check_options(pycolmap.GlobalPipelineOptions, mp["global"], "mapping.global")


def pairs_name(conf: Mapping[str, Any]) -> str:
    return f"pairs-{conf['retrieval']}.txt"


# settings that change how fast a stage runs, not what it writes: no rerun when they change
_SPEED_ONLY = ("num_threads", "device")


def _settings(conf: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in conf.items() if k not in _SPEED_ONLY}


def _images_key(image_dir: Path, names: Sequence[str]) -> list[Any]:
    return [[*file_signature(image_dir / n)[1:], n] for n in names]


class _Runner:
    """Runs or skips stages, timing them, and refuses to replace foreign files."""

    def __init__(self, outputs: Path, overwrite: bool) -> None:
        self.state = StageState(outputs)
        self.overwrite = overwrite
        self.seconds: dict[str, float] = {}  # this run (0 for a skipped stage)
        self.built: dict[str, float] = {}  # the run that built each output
        self.skipped: list[str] = []

    def foreign(self, plan: Mapping[str, Sequence[Path]]) -> list[Path]:
        """The files in ``plan`` (stage -> files it writes) that exist but no run recorded."""
        # a folder from before the run files were recorded: its stages.json vouches for them
        legacy = bool(self.state.data) and RUN_RECORD not in self.state.data
        return [
            p
            for name, paths in plan.items()
            for p in paths
            if p.exists() and not self.state.owns(name, p) and not (legacy and name == RUN_RECORD)
        ]

    def check_foreign(self, plan: Mapping[str, Sequence[Path]]) -> list[Path]:
        """Refuse (before anything is written) when a file of any stage is foreign.

        Returns the foreign files (replaced, as ``overwrite`` allows).
        """
        found = self.foreign(plan)
        if found and not self.overwrite:
            more = f" (and {len(found) - 1} more: {', '.join(p.name for p in found[1:4])})"
            raise OutputExistsError(
                f"{found[0]} exists but no earlier megaloc-sfm run in this folder recorded it"
                f"{more if len(found) > 1 else ''}; pass --overwrite to replace it or choose "
                "another --outputs"
            )
        return found

    def stage(
        self,
        name: str,
        key: str,
        outputs: Sequence[Path],
        body: Callable[[], dict[str, Any]],
        owns: Sequence[Path] | None = None,
    ) -> dict[str, Any]:
        """Run ``body`` unless ``name`` is recorded with ``key`` and ``outputs`` exist.

        ``owns``: the files the stage writes (default ``outputs``; empty for a
        stage that adds to an earlier stage's file). They are recorded as the
        stage's before ``body`` runs, and the stage as done only after it
        returns: an interrupted stage is redone by the next run.
        """
        if self.state.is_done(name, key, outputs):
            logger.info("stage %s: up to date, skipped", name)
            self.skipped.append(name)
            self.seconds[name] = 0.0
            self.built[name] = float(self.state.data[name].get("seconds", 0.0))
            return dict(self.state.data[name].get("info", {}))
        owns = list(outputs if owns is None else owns)
        self.state.start(name, owns)
        logger.info("stage %s ...", name)
        tic = time.perf_counter()
        info = body()
        self.seconds[name] = self.built[name] = round(time.perf_counter() - tic, 3)
        self.state.mark(name, key, owns=owns, info=info, seconds=self.seconds[name])
        return info


def main(
    conf: Mapping[str, Any] | None,
    images: Path,
    outputs: Path,
    *,
    image_list: Path | Sequence[str] | None = None,
    weights: str | Path | None = None,
    model: Any | None = None,
    overwrite: bool = False,
) -> Path:
    """Build a model of ``images`` in ``outputs``; returns ``outputs / "sfm"``.

    Raises:
        MappingError: no model, or fewer than ``min_registered`` images
            registered (everything built so far is kept, summary included).
        WeightsError: MegaLoc weights not found (retrieval ``megaloc`` only).
    """
    from ..io.images import list_images

    conf = merge_conf(default_conf, conf)
    check_conf(conf)
    images, outputs = Path(images), Path(outputs)
    names = list_images(images, image_list)
    retrieval = conf["retrieval"]
    desc_path = outputs / DESCRIPTORS_NAME
    pairs_path = outputs / pairs_name(conf)
    database = outputs / DATABASE_NAME
    sfm_dir = outputs / SFM_NAME
    work = outputs / WORK_NAME
    run_files = [outputs / n for n in (CONFIG_NAME, SUMMARY_NAME, PLOT_NAME)]

    # every stage's files are checked before anything is written
    run = _Runner(outputs, overwrite)
    plan: dict[str, list[Path]] = {
        RUN_RECORD: run_files,
        "descriptors": [desc_path] if retrieval == "megaloc" else [],
        "pairs": [pairs_path],
        "features": [database],
        "mapping": [sfm_dir, work],
    }
    replaced = run.check_foreign(plan)
    outputs.mkdir(parents=True, exist_ok=True)
    run.state.start(RUN_RECORD, run_files)
    save_yaml(conf, outputs / CONFIG_NAME)
    log_file = start_colmap_log(outputs)
    img_key = _images_key(images, names)

    # 1. global descriptors (megaloc retrieval only)
    desc_key = fingerprint({"d": conf["descriptors"], "w": str(weights), "img": img_key})
    if retrieval == "megaloc":
        desc_conf_key = fingerprint({"d": conf["descriptors"], "w": str(weights)})
        before = run.state.data.get("descriptors", {}).get("info", {}).get("conf_key")

        def make_descriptors() -> dict[str, Any]:
            # same settings: complete the file (new images, or those an interrupted run
            # did not reach); other settings, or a foreign file replaced: start anew
            fresh = (before is not None and before != desc_conf_key) or desc_path in replaced
            info = megaloc_descriptors(
                conf["descriptors"],
                images,
                names,
                desc_path,
                weights=weights,
                model=model,
                overwrite=fresh,
            )
            return {**info, "conf_key": desc_conf_key}

        run.stage("descriptors", desc_key, [desc_path], make_descriptors)

    # 2. pairs
    pair_conf = {k: conf[k] for k in ("retrieval", "num_pairs", "sequential_overlap", "pairs")}
    pair_inputs = [desc_path] if retrieval == "megaloc" else []
    pairs_key = fingerprint({"p": pair_conf, "names": names}, pair_inputs)

    def make_pairs() -> dict[str, Any]:
        if retrieval == "megaloc":
            megaloc_pairs(conf["pairs"], desc_path, names, int(conf["num_pairs"]), pairs_path)
            return {"pairs": len(matching.unique_pairs(matching.read_pairs(pairs_path)))}
        if retrieval == "exhaustive":
            pairs = matching.exhaustive_pairs(names)
        else:
            pairs = matching.sequential_pairs(names, int(conf["sequential_overlap"]))
        matching.write_pairs(pairs_path, pairs)
        return {"pairs": len(pairs)}

    pair_info = run.stage("pairs", pairs_key, [pairs_path], make_pairs)

    # 3. SIFT features into the database (a partial one of an interrupted run is redone)
    feat_key = fingerprint({"f": _settings(conf["features"]), "img": img_key})

    def make_features() -> dict[str, Any]:
        run.state.forget("matching")  # its matches go with the old database
        for suffix in ("", "-wal", "-shm"):
            Path(str(database) + suffix).unlink(missing_ok=True)
        features.extract_database(conf["features"], images, database, names)
        return {"images": len(names)}

    run.stage("features", feat_key, [database], make_features)

    # 4. matching of exactly those pairs, with geometric verification; done only when every
    # listed pair is in the database (a redo clears what an interrupted run left)
    match_key = fingerprint({"m": _settings(conf["matching"]), "f": feat_key}, [pairs_path])

    def make_matches() -> dict[str, Any]:
        with pycolmap.Database.open(database) as db:
            db.clear_matches()
            db.clear_two_view_geometries()
        return matching.match_database(conf["matching"], database, pairs_path)

    match_info = run.stage("matching", match_key, [database], make_matches, owns=[])

    # 5. mapping
    map_key = fingerprint({"m": _settings(conf["mapping"]), "k": match_key})

    def make_models() -> dict[str, Any]:
        _remove_tree(work)  # what an interrupted run left
        models = reconstruction.run_mapping(conf["mapping"], database, images, work)
        counts = reconstruction.save_models(models, sfm_dir)  # none: stale files removed
        _remove_tree(work)
        return {"models": counts}

    map_info = run.stage("mapping", map_key, [sfm_dir], make_models, owns=[sfm_dir, work])

    summary: dict[str, Any] = {
        "images": len(names),
        "retrieval": retrieval,
        "mapper": conf["mapping"]["mapper"],
        "models": map_info.get("models", []),
        "pairs": {
            "listed": pair_info.get("pairs"),
            "matched": match_info.get("matched"),
            "verified": match_info.get("verified"),
            "exhaustive": matching.num_exhaustive(len(names)),
        },
        "seconds": run.seconds,
        "seconds_when_built": run.built,
        "skipped": run.skipped,
        "pycolmap_log": log_file.name if log_file else None,
    }
    n_ex = summary["pairs"]["exhaustive"]
    summary["pairs"]["fraction_of_exhaustive"] = (
        round(summary["pairs"]["listed"] / n_ex, 4) if n_ex else None
    )
    rec = None
    if summary["models"]:
        rec = pycolmap.Reconstruction(str(sfm_dir))
        summary.update(reconstruction.model_stats(rec, len(names)))
        summary["registered_of_total"] = f"{summary['registered']}/{len(names)}"
        summary["unregistered"] = sorted(set(names) - set(reconstruction.registered_names(rec)))
        summary["plot"] = _plot(rec, outputs / PLOT_NAME)
    else:
        summary.update({"registered": 0, "total": len(names)})
    _write_json(summary, outputs / SUMMARY_NAME)
    if rec is None:
        raise reconstruction.MappingError(
            f"no model could be built from {len(names)} images ({match_info.get('verified')} "
            f"verified pairs of {pair_info.get('pairs')}); outputs kept in {outputs}. Try "
            "retrieval: exhaustive, a larger --num or a larger --max-image-size"
        )
    need = int(conf["min_registered"])
    if summary["registered"] < need:
        raise reconstruction.MappingError(
            f"only {summary['registered']} of {len(names)} images registered, fewer than "
            f"--min-registered {need}; the model and summary are kept in {outputs}"
        )
    return sfm_dir


def start_colmap_log(outputs: Path) -> Path | None:
    """Send pycolmap's (glog) log to ``outputs/pycolmap-<time>.<pid>``; returns that file.

    glog appends the time and process id to the prefix; the file appears with
    pycolmap's first message.
    """
    before = set(outputs.glob(LOG_PREFIX + "*"))
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(outputs / LOG_PREFIX))
    pycolmap.logging.info(f"megaloc-sfm writing to {outputs}")
    new = sorted(set(outputs.glob(LOG_PREFIX + "*")) - before, key=lambda p: p.stat().st_mtime)
    return new[-1] if new else None


def _plot(rec: pycolmap.Reconstruction, path: Path) -> str | None:
    try:
        from ..viz import plot_reconstruction_topdown
    except ImportError:
        from .plot import plot_reconstruction_topdown
    try:
        plot_reconstruction_topdown(rec, path)
    except Exception as err:  # a plot must never lose a finished model
        logger.warning("could not draw %s: %s", path, err)
        return None
    return path.name


def _write_json(data: Mapping[str, Any], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


def _remove_tree(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)
