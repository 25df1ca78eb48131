"""Where MegaLoc's weights come from, and loading them safely.

Resolution order: an explicit path (``--weights``), the ``MEGALOC_WEIGHTS``
environment variable, then the Hugging Face hub (``gberton/MegaLoc``,
``model.safetensors``) through huggingface_hub's cache, which honours
``HF_HUB_OFFLINE``. ``.safetensors`` files load without pickle; ``.pt``,
``.pth`` and ``.ckpt`` only through ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from .errors import WeightsError
from .models.megaloc import MegaLoc

logger = logging.getLogger(__name__)

HUB_REPO = "gberton/MegaLoc"
HUB_FILE = "model.safetensors"
ENV_VAR = "MEGALOC_WEIGHTS"
#: where the SHA-256 of local weights files is remembered (else $XDG_CACHE_HOME/megaloc_sfm)
CACHE_ENV = "MEGALOC_SFM_CACHE"
_HASHES_KEPT = 32
PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt")
HOW_TO = (
    f"pass --weights PATH (a .safetensors or .pt/.pth/.ckpt file), set {ENV_VAR}=PATH, or "
    f"download {HUB_FILE} from https://huggingface.co/{HUB_REPO} on a machine with internet "
    "(it is then read from the Hugging Face cache)"
)


@dataclass(frozen=True)
class WeightsInfo:
    """Where a checkpoint was found.

    Attributes:
        path: the local file.
        source: "argument", "env" or "hub".
        description: human-readable origin, e.g. a path or ``hf://gberton/MegaLoc@<rev>``.
        sha256: the file's SHA-256 for local files (argument or env), else None.
        revision: the hub commit for hub files, else None.
    """

    path: Path
    source: str
    description: str
    sha256: str | None = None
    revision: str | None = None

    def as_attrs(self) -> dict[str, str]:
        """Flat string attributes for output files (HDF5 attrs, JSON)."""
        return {
            "weights": self.description,
            "weights_source": self.source,
            "weights_sha256": self.sha256 or "",
            "weights_revision": self.revision or "",
        }


def sha256_file(path: Path, chunk: int = 1 << 24) -> str:
    """The SHA-256 of a file, read in full."""
    h = hashlib.sha256()
    with open(path, "rb") as fd:
        while block := fd.read(chunk):
            h.update(block)
    return h.hexdigest()


def hash_cache_file() -> Path:
    """The JSON file that remembers weights hashes: ``$MEGALOC_SFM_CACHE/weights-sha256.json``.

    Without ``$MEGALOC_SFM_CACHE``: ``$XDG_CACHE_HOME/megaloc_sfm`` (default ``~/.cache``).
    """
    root = os.environ.get(CACHE_ENV)
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        root = str(Path(xdg) / "megaloc_sfm")
    return Path(root).expanduser() / "weights-sha256.json"


def _read_hashes(cache: Path) -> dict[str, dict]:
    try:
        data = json.loads(cache.read_text())
    except (OSError, ValueError):
        return {}
    return {k: v for k, v in data.items() if isinstance(v, dict)} if isinstance(data, dict) else {}


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a (large) weights file, read once per version of the file.

    The hash is remembered in :func:`hash_cache_file` with the file's resolved path,
    size and modification time, and reused while all three are unchanged, so that
    each run does not read a 0.9 GB checkpoint again. A cache that cannot be read
    or written only costs the reading of the file.
    """
    path = Path(path).resolve()
    st = path.stat()
    stamp = {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    cache = hash_cache_file()
    hashes = _read_hashes(cache)
    entry = hashes.get(str(path), {})
    if all(entry.get(k) == v for k, v in stamp.items()) and isinstance(entry.get("sha256"), str):
        return entry["sha256"]
    logger.info("computing the SHA-256 of %s (once per version of the file)", path)
    digest = sha256_file(path)
    hashes.pop(str(path), None)
    hashes[str(path)] = {**stamp, "sha256": digest}  # newest last; the oldest are dropped
    kept = dict(list(hashes.items())[-_HASHES_KEPT:])
    tmp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(kept, indent=1))
        os.replace(tmp, cache)
    except OSError as err:
        logger.debug("weights hash not remembered in %s: %s", cache, err)
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return digest


def _local(path: str | Path, source: str) -> WeightsInfo:
    """A local checkpoint, kept under the name given: a link (a Hugging Face snapshot
    ``model.safetensors`` points at a blob without suffix) keeps its format suffix."""
    p = Path(path).expanduser()
    where = "--weights" if source == "argument" else ENV_VAR
    if p.is_dir():
        raise WeightsError(
            f"weights path {p} (from {where}) is a folder: give the checkpoint file in it "
            f"(e.g. {p / HUB_FILE})"
        )
    if not p.is_file():
        raise WeightsError(f"weights file not found: {p} (from {where}); {HOW_TO}")
    p = p.absolute()
    return WeightsInfo(p, source, str(p), sha256=file_sha256(p))


def _from_hub() -> WeightsInfo:
    try:
        from huggingface_hub import hf_hub_download
    except ImportError as err:  # pragma: no cover - a declared dependency
        raise WeightsError(f"huggingface_hub is not installed; {HOW_TO}") from err
    from huggingface_hub import try_to_load_from_cache

    offline = os.environ.get("HF_HUB_OFFLINE", "").lower() in {"1", "true", "yes", "on"}
    cached = try_to_load_from_cache(HUB_REPO, HUB_FILE)
    try:
        if isinstance(cached, str):  # already downloaded: no network round trip
            path = Path(cached)
        else:
            if not offline:
                logger.info(
                    "downloading %s/%s from the Hugging Face hub (with no network, the hub "
                    "retries for about 25 s; --weights PATH needs none)", HUB_REPO, HUB_FILE,
                )  # fmt: skip
            path = Path(hf_hub_download(HUB_REPO, HUB_FILE, local_files_only=offline))
    except Exception as err:  # the hub raises many types: offline, DNS, HTTP, missing cache
        mode = "the local Hugging Face cache (HF_HUB_OFFLINE is set)" if offline else "the hub"
        raise WeightsError(
            f"no MegaLoc weights found: no --weights, no {ENV_VAR}, and {HUB_REPO}/{HUB_FILE} "
            f"could not be had from {mode} ({type(err).__name__}); {HOW_TO}"
        ) from err
    revision = path.parent.name if path.parent.parent.name == "snapshots" else None
    desc = f"hf://{HUB_REPO}/{HUB_FILE}" + (f"@{revision}" if revision else "")
    return WeightsInfo(path, "hub", desc, revision=revision)


def resolve_weights(weights: str | Path | None = None) -> WeightsInfo:
    """Find the checkpoint: explicit path, then ``$MEGALOC_WEIGHTS``, then the hub cache.

    An empty path given explicitly (``--weights ""``, an unset shell variable) is an
    error, not a silent fallback; an empty ``$MEGALOC_WEIGHTS`` counts as unset.
    """
    if weights is not None and not str(weights).strip():
        raise WeightsError(f"--weights is empty; give a checkpoint path, or leave it out. {HOW_TO}")
    if weights:
        return _local(weights, "argument")
    env = os.environ.get(ENV_VAR)
    if env:
        return _local(env, "env")
    return _from_hub()


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a checkpoint file into a plain ``name -> tensor`` dict (no model checks)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            sd = load_file(str(path))
        except Exception as err:
            raise WeightsError(
                f"cannot read {path} as safetensors ({err}); the file may be truncated or "
                f"corrupt: {_redownload(path)}"
            ) from err
    elif suffix in PICKLE_SUFFIXES:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise WeightsError(
                f"cannot read {path} with torch.load(weights_only=True) ({type(err).__name__}: "
                f"{err}); it is not a PyTorch checkpoint, or it is truncated or corrupt, or it "
                "holds objects other than tensors"
            ) from err
        sd = _unwrap(obj, path)
    else:
        raise WeightsError(
            f"unknown weights format '{suffix}' for {path}: use .safetensors, .pt, .pth or .ckpt"
        )
    return {k.removeprefix("module."): v for k, v in sd.items()}


def _redownload(path: Path) -> str:
    """What to do about a damaged file: a Hugging Face cache file is reused until deleted."""
    if path.parent.parent.name == "snapshots":
        blob = path.resolve()
        return (
            f"delete {path} and {blob} from the Hugging Face cache so that the next run "
            "downloads it again, or pass --weights PATH"
        )
    return "download it again"


def _unwrap(obj: object, path: Path) -> dict[str, torch.Tensor]:
    if isinstance(obj, dict):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise WeightsError(
            f"{path} does not hold a state dict (a dict of tensors, possibly under "
            "'state_dict' or 'model')"
        )
    return obj


def check_state_dict(
    sd: dict[str, torch.Tensor],
    expected: dict[str, torch.Size],
    path: Path,
    what: str = "a MegaLoc checkpoint",
    advice: str = f"Give MegaLoc's {HUB_FILE} ({HUB_REPO}) or a {HUB_FILE} megaloc-train wrote",
) -> None:
    """Raise WeightsError listing missing, unexpected and mis-shaped tensors (``path`` is not
    ``what``; ``advice`` says what to give instead)."""
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    shapes = [
        f"{k} {tuple(sd[k].shape)} (expected {tuple(v)})"
        for k, v in expected.items()
        if k in sd and tuple(sd[k].shape) != tuple(v)
    ]
    problems = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", shapes)):
        if items:
            more = f", ... ({len(items) - 5} more)" if len(items) > 5 else ""
            problems.append(f"{len(items)} {label}: {', '.join(items[:5])}{more}")
    if problems:
        raise WeightsError(f"{path} is not {what}: " + "; ".join(problems) + f". {advice}")


def load_megaloc(
    weights: str | Path | None = None, device: str | torch.device = "cpu", fused: bool = True
) -> tuple[MegaLoc, WeightsInfo]:
    """Build MegaLoc, load its weights strictly, move it to ``device``, eval mode.

    Returns:
        ``(model, info)``; ``info`` says where the weights came from.
    Raises:
        WeightsError: no weights found, unreadable file, or tensors that do not match.
    """
    info = resolve_weights(weights)
    sd = load_state_dict(info.path)
    with torch.device("meta"):
        model = MegaLoc(fused=fused)
    expected = {k: v.shape for k, v in model.state_dict().items()}
    check_state_dict(sd, expected, info.path)
    model.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True, assign=True)
    logger.info("loaded MegaLoc weights from %s", info.description)
    model.weights_info = info  # read by the stages that record where descriptors came from
    return model.to(device).eval(), info


def save_weights(state_dict: dict[str, torch.Tensor], path: str | Path) -> Path:
    """Write a state dict as ``.safetensors`` atomically (a kill leaves the old file intact)."""
    from safetensors.torch import save_file

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in state_dict.items()}, str(tmp))
    os.replace(tmp, path)
    return path
