"""extract from Python as hloc users call it: a model in training mode, hloc's keywords,
more workers than CPUs; and what megaloc-pairs and megaloc-extract print."""

from __future__ import annotations

import logging
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import SMALL_SFM_NAMES, copy_images

import megaloc_sfm
from megaloc_sfm import extract
from megaloc_sfm import pairs as stage
from megaloc_sfm.config import ConfigError
from megaloc_sfm.io.h5 import read_descriptors
from megaloc_sfm.io.pairs import read_pairs

PRESET = "megaloc-max224"
NAMES = SMALL_SFM_NAMES[:3]


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sources = {n: f"sacre_coeur/{n}" for n in NAMES}
    return copy_images(tmp_path_factory.mktemp("api_photos"), sources)


def _descriptors(path: Path) -> np.ndarray:
    names, x = read_descriptors(path, NAMES)
    assert list(names) == NAMES
    return np.asarray(x, np.float32)


def test_a_model_in_training_mode_gives_the_eval_descriptors(photos, tmp_path, fill_rule_model):
    """MegaLoc() is in training mode (SALAD's dropout on): extract describes in eval mode
    and gives the model back in the mode it came in."""
    reference = extract.run(PRESET, photos, tmp_path / "eval.h5", model=fill_rule_model)
    fill_rule_model.train()
    try:
        extract.run(PRESET, photos, tmp_path / "train.h5", model=fill_rule_model)
        assert fill_rule_model.training, "the caller's model was left in eval mode"
    finally:
        fill_rule_model.eval()
    np.testing.assert_array_equal(
        _descriptors(tmp_path / "train.h5"), _descriptors(reference.output)
    )


def test_a_wrapper_in_training_mode_leaves_its_model_in_eval_mode(
    photos, tmp_path, fill_rule_model
):
    """Each module gets its own mode back: a new wrapper (training mode, as every new
    torch Module) around the shared eval-mode model does not switch that model to training."""
    import torch

    class Wrapper(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = fill_rule_model

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.net(x)

    wrapper = Wrapper()
    assert wrapper.training and not fill_rule_model.training
    extract.run(PRESET, photos, tmp_path / "w.h5", model=wrapper)
    assert wrapper.training
    assert not any(m.training for m in fill_rule_model.modules())


def test_workers_are_capped_at_the_usable_cpus(photos, tmp_path, fill_rule_model, monkeypatch):
    monkeypatch.setattr(extract, "available_cpus", lambda: 1)
    conf = {**extract.get_conf(PRESET), "num_workers": 3}
    with pytest.MonkeyPatch.context() as m:
        seen: list[int] = []
        loader = extract.DataLoader

        def spy(*args, **kwargs):
            seen.append(kwargs["num_workers"])
            return loader(*args, **kwargs)

        m.setattr(extract, "DataLoader", spy)
        report = extract.run(conf, photos, tmp_path / "d.h5", model=fill_rule_model)
    assert seen == [1] and sorted(report.extracted) == sorted(NAMES)


def test_hloc_keywords_export_dir_feature_path_and_as_half(photos, tmp_path, fill_rule_model):
    out = extract.main(PRESET, photos, export_dir=tmp_path / "exports", model=fill_rule_model)
    assert out == tmp_path / "exports" / f"{extract.get_conf(PRESET)['output']}.h5"
    path = tmp_path / "mine.h5"
    got = extract.main(
        PRESET, photos, export_dir=tmp_path / "ignored", feature_path=path, as_half=True,
        model=fill_rule_model,
    )  # fmt: skip
    assert got == path and not (tmp_path / "ignored").exists()  # feature_path wins, as in hloc
    with h5py.File(path, "r") as f:
        assert f[NAMES[0]]["global_descriptor"].dtype == np.float16
    np.testing.assert_allclose(_descriptors(path), _descriptors(out), atol=1e-3)
    with pytest.raises(ConfigError, match="give output, or hloc's export_dir or feature_path"):
        extract.main(PRESET, photos, tmp_path / "a.h5", export_dir=tmp_path)
    with pytest.raises(ConfigError, match="needs output"):
        extract.main(PRESET, photos)
    with pytest.raises(ConfigError, match="as_half must be true or false"):
        extract.main(PRESET, photos, tmp_path / "b.h5", as_half="yes")
    assert not (tmp_path / "a.h5").exists() and not (tmp_path / "b.h5").exists()


def test_pairs_main_takes_hlocs_num_matched_and_names_a_swapped_call(scene):
    tmp, _, _, h5 = scene
    hloc = read_pairs(stage.main(None, h5, tmp / "p.txt", num_matched=2))
    assert hloc and hloc == read_pairs(stage.main(None, h5, tmp / "n.txt", num=2))
    assert hloc != read_pairs(stage.main(None, h5, tmp / "m.txt", num=3))
    with pytest.raises(TypeError, match="num or hloc's num_matched, not both"):
        stage.main(None, h5, tmp / "q.txt", num=2, num_matched=2)
    with pytest.raises(ConfigError, match="the conf comes first, then the descriptors"):
        stage.main(str(h5), tmp / "r.txt", num_matched=2)


def test_pairs_cli_says_on_stdout_what_it_wrote(scene, capsys):
    from megaloc_sfm.cli.pairs import main

    tmp, names, _, h5 = scene
    assert main(["--descriptors", str(h5), "--output", str(tmp / "p.txt"), "--num", "3"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    n = len(read_pairs(tmp / "p.txt"))
    assert out == [f"{tmp / 'p.txt'}: {n} pairs of {len(names)} queries"]


def test_extract_cli_names_the_option_of_a_bad_value(photos, tmp_path, capsys):
    from megaloc_sfm.cli.extract import main

    args = ["--images", str(photos), "--output", str(tmp_path / "x.h5")]
    assert main([*args, "--batch-size", "0"]) == 1
    assert "error: --batch-size must be an integer >= 1, not 0" in capsys.readouterr().err
    assert main([*args, "--fold-every", "0"]) == 1
    assert "error: --fold-every must be an integer >= 1" in capsys.readouterr().err


def test_dir_lists_the_lazy_names(caplog: pytest.LogCaptureFixture):
    with caplog.at_level(logging.DEBUG):
        listed = dir(megaloc_sfm)
    assert {"MegaLoc", "load_megaloc", "__version__"} <= set(listed)
