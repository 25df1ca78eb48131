"""What an installed megaloc_sfm carries and leaves alone: metadata, bundled configs, the
caller's matplotlib backend and pycolmap log."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

import megaloc_sfm
from megaloc_sfm import config

ROOT = Path(__file__).resolve().parents[1]
FROM_REPO = Path(megaloc_sfm.__file__).resolve().parent == ROOT / "megaloc_sfm"


def _pyproject() -> dict[str, Any]:
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _names(requirements: list[str]) -> set[str]:
    return {r.split(">")[0].split("=")[0].split("[")[0].strip().lower() for r in requirements}


def test_metadata_licence_and_requirements() -> None:
    meta = _pyproject()
    assert "setuptools>=77" in meta["build-system"]["requires"]  # SPDX licence expressions
    project = meta["project"]
    assert project["license"] == "MIT"
    assert project["license-files"] == ["LICENSE"]
    licence = (ROOT / "LICENSE").read_text()
    assert licence.startswith("MIT License") and "megaloc_sfm contributors" in licence
    # pycolmap 4.0 introduced the option classes and functions the stages use
    assert "pycolmap>=4.0" in project["dependencies"]
    core = _names(project["dependencies"])
    assert not core & {"kornia", "scipy"}, "only train/ uses scipy; nothing imports kornia"
    extras = project["optional-dependencies"]
    assert "scipy" in _names(extras["train"]) and "scipy" in _names(extras["dev"])


def test_package_data_lists_configs_and_marker() -> None:
    data = _pyproject()["tool"]["setuptools"]["package-data"]["megaloc_sfm"]
    assert "configs/*.yaml" in data and "py.typed" in data
    assert (ROOT / "megaloc_sfm" / "py.typed").is_file()
    assert {"sfm", "sfm_global", "localize", "train", "train_colmap"} <= set(
        config.bundled_configs()
    )


@pytest.mark.skipif(not FROM_REPO, reason="megaloc_sfm is imported from an installed copy")
def test_repo_configs_are_the_bundled_ones() -> None:
    """configs/ is a link to the package's folder: one copy of each YAML file."""
    assert (ROOT / "configs").resolve() == config.BUNDLED_DIR.resolve()
    assert not list((ROOT / "megaloc_sfm").glob("*.yaml"))


def test_config_names_resolve_outside_the_repo(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    bundled = config.BUNDLED_DIR / "sfm_global.yaml"
    assert config.config_path("sfm_global") == bundled
    assert config.config_path("sfm_global.yaml") == bundled
    assert config.config_path(Path("sfm_global")) == bundled
    assert config.load_config("sfm_global")["mapping"]["mapper"] == "global"
    # a file that exists wins over the bundled one of that name
    (tmp_path / "sfm_global.yaml").write_text("retrieval: exhaustive\n")
    assert config.config_path("sfm_global.yaml") == Path("sfm_global.yaml")
    assert config.load_config("sfm_global.yaml") == {"retrieval": "exhaustive"}
    # a path with a folder is taken as it is; the error lists the bundled names
    for missing in ("configs/sfm.yaml", "no_such_config", "sfm.json"):
        with pytest.raises(config.ConfigError, match=r"bundled configs .*sfm_global") as err:
            config.config_path(missing)
        assert f"config file not found: {missing}" in str(err.value)
    with pytest.raises(config.ConfigError, match=r"--config sfm is the bundled one"):
        config.config_path("configs/sfm.yaml")


def test_cli_config_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from megaloc_sfm.cli import localize, sfm, train

    monkeypatch.chdir(tmp_path)
    args = sfm.build_parser().parse_args(
        ["--images", "i", "--outputs", "o", "--config", "sfm_global"]
    )
    assert sfm.conf_from_args(args)["mapping"]["mapper"] == "global"
    args = localize.build_parser().parse_args(["--config", "localize.yaml"])
    assert localize.conf_from_args(args)["num"] == 10
    args = train.build_parser().parse_args(["--config", "train_colmap", "--output", "run"])
    assert train.conf_from_args(args)["train"]["iterations"] == 2000
    args = sfm.build_parser().parse_args(["--images", "i", "--outputs", "o", "--config", "x"])
    with pytest.raises(config.ConfigError, match="bundled configs"):
        sfm.conf_from_args(args)


def _key_paths(conf: Mapping[str, Any], prefix: str = "") -> set[str]:
    """Every key of ``conf``, nested ones as ``a.b``; empty mappings are leaves (open slots)."""
    out = set()
    for key, value in conf.items():
        out.add(prefix + key)
        if isinstance(value, Mapping) and value:
            out |= _key_paths(value, f"{prefix}{key}.")
    return out


def test_sfm_yaml_is_the_full_default() -> None:
    """configs/sfm.yaml (documented as the full default) has every default key, at its value."""
    from megaloc_sfm.colmap import sfm_conf

    shipped = config.load_config("sfm")
    missing = _key_paths(sfm_conf.default_conf) - _key_paths(shipped)
    assert not missing, f"configs/sfm.yaml lacks {sorted(missing)}"
    assert config.merge_conf(sfm_conf.default_conf, shipped) == sfm_conf.default_conf


CALLER = """
import matplotlib
matplotlib.use("svg")
import matplotlib.pyplot as plt
import pycolmap
from megaloc_sfm import viz_pairs, viz_sfm

mine = plt.figure()
viz_pairs.plot_pair_matrix([("a.jpg", "b.jpg"), ("b.jpg", "c.jpg")], "pairs.png", dpi=40)
opts = pycolmap.SyntheticDatasetOptions()
opts.num_points3D = 60
viz_sfm.plot_reconstruction_topdown(pycolmap.synthesize_dataset(opts), "top.png", dpi=40)
print(matplotlib.get_backend(), plt.get_fignums(), plt.gcf() is mine)
"""


def test_pictures_leave_the_callers_backend(tmp_path: Path) -> None:
    """A caller's backend and figures (a notebook's) stay as they were after our pictures."""
    done = subprocess.run(
        [sys.executable, "-c", CALLER],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["svg", "[1]", "True"]
    for name in ("pairs.png", "top.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_figures_need_no_pyplot(tmp_path: Path) -> None:
    from megaloc_sfm import plotting

    fig, ax = plotting.subplots(figsize=(2, 2), dpi=50)
    ax.plot([0, 1], [0, 1])
    path = plotting.save_figure(fig, tmp_path / "f.png", dpi=50)
    plotting.close(fig)
    assert path.read_bytes()[:4] == b"\x89PNG"
    assert fig.canvas.manager is None  # not one of pyplot's figures


def _open_files(folder: Path) -> list[str]:
    out = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith(str(folder)):
            out.append(target)
    return out


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc (Linux)")
def test_colmap_log_is_given_back(tmp_path: Path) -> None:
    """pycolmap's log goes to outputs only inside the ColmapLog context, even on an error."""
    import pycolmap

    from megaloc_sfm.colmap.runner import ColmapLog

    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(RuntimeError, match="stage failed"), ColmapLog(out) as log:
        assert log.wrap(lambda: {})()["pycolmap_log"]
        assert _open_files(out), "the log should be open while the stages run"
        raise RuntimeError("stage failed")
    assert _open_files(out) == [], "the pycolmap log file was left open"
    (name,) = [p.name for p in out.iterdir()]
    size = (out / name).stat().st_size
    pycolmap.logging.info("pycolmap work after the run")
    log.close()  # again: nothing happens
    assert (out / name).stat().st_size == size
    assert [p.name for p in out.iterdir()] == [name]


@pytest.mark.slow
def test_wheel_contents(tmp_path: Path) -> None:
    """The wheel (built offline from a copy of the sources) ships configs, marker, licence."""
    src = tmp_path / "src"
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(
        ROOT / "megaloc_sfm", src / "megaloc_sfm", ignore=shutil.ignore_patterns("__pycache__")
    )
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
    done = subprocess.run(
        [*cmd, "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    (wheel,) = (tmp_path / "dist").glob("megaloc_sfm-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        (meta,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        text = z.read(meta).decode()
    bundled = {f"megaloc_sfm/configs/{n}.yaml" for n in config.bundled_configs()}
    assert bundled <= names and "megaloc_sfm/py.typed" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "License-Expression: MIT" in text and "Requires-Dist: pycolmap>=4.0" in text
    assert "Requires-Dist: kornia" not in text


@pytest.mark.parametrize(("version", "ok"), [("4.2.1", True), ("4.0.0", True), ("3.13.0", False)])
def test_pycolmap_older_than_4_is_refused_in_one_line(version, ok):
    """pycolmap 3.x lacks the API the stages call (pyproject says >= 4.0); pip may keep an
    older one, which must not fail midway with an AttributeError."""
    from megaloc_sfm.colmap import PycolmapVersionError, check_pycolmap_version

    if ok:
        check_pycolmap_version(version)
    else:
        with pytest.raises(PycolmapVersionError, match=r"need pycolmap >= 4\.0, found 3\.13\.0"):
            check_pycolmap_version(version)


@pytest.mark.parametrize(
    "module", ["extract", "merge", "pairs", "sfm", "localize", "train", "evaluate", "viz"]
)
def test_help_loads_no_torch(module: str) -> None:
    """`megaloc-X --help` answers at once: building the parser imports no torch (1.5 s)."""
    code = (
        f"import sys; from megaloc_sfm.cli.{module} import build_parser; build_parser()\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
