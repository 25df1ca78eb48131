"""Resolving and loading checkpoints: formats, wrappers and clear errors."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import pytest
import torch
from safetensors.torch import save_file

from megaloc_sfm.errors import WeightsError
from megaloc_sfm.testing import fill_tensor
from megaloc_sfm.weights import ENV_VAR, load_megaloc, load_state_dict, resolve_weights


def test_safetensors_loads_strictly(fill_rule_weights, fill_rule_model):
    info = resolve_weights(fill_rule_weights)
    assert info.source == "argument" and info.path == fill_rule_weights.resolve()
    assert len(info.sha256) == 64
    name = "backbone.blocks.3.attn.qkv.weight"
    got = fill_rule_model.state_dict()[name]
    assert torch.equal(got, fill_tensor(name, got.shape))


def test_wrapped_pth_with_module_prefix(tmp_path, fill_rule_weights, fill_rule_model):
    sd = load_state_dict(fill_rule_weights)
    path = tmp_path / "wrapped.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in sd.items()}, "epoch": 3}, path)
    model, info = load_megaloc(path)
    assert info.path == path.resolve()
    ref = fill_rule_model.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in model.state_dict().items())
    under_model = tmp_path / "under_model.ckpt"
    torch.save({"model": {"aggregator.linear.bias": sd["aggregator.linear.bias"]}}, under_model)
    assert list(load_state_dict(under_model)) == ["aggregator.linear.bias"]


def test_env_variable_is_used(monkeypatch, fill_rule_weights):
    monkeypatch.setenv(ENV_VAR, str(fill_rule_weights))
    assert resolve_weights().source == "env"
    monkeypatch.setenv(ENV_VAR, "/nonexistent/megaloc.safetensors")
    with pytest.raises(WeightsError, match=f"/nonexistent/megaloc.safetensors.*{ENV_VAR}"):
        resolve_weights()


def test_explicit_path_beats_env(monkeypatch, fill_rule_weights):
    monkeypatch.setenv(ENV_VAR, "/nonexistent/x.safetensors")
    assert resolve_weights(fill_rule_weights).source == "argument"


def test_truncated_file(tmp_path, fill_rule_weights):
    bad = tmp_path / "truncated.safetensors"
    with open(fill_rule_weights, "rb") as src:
        bad.write_bytes(src.read(1 << 20))
    with pytest.raises(WeightsError, match="truncated or corrupt"):
        load_megaloc(bad)


def test_renamed_tensor_is_listed(tmp_path):
    path = tmp_path / "renamed.safetensors"
    save_file({"aggregator.linear.biasX": torch.zeros(8448)}, str(path))
    with pytest.raises(WeightsError) as err:
        load_megaloc(path)
    msg = str(err.value)
    assert "189 missing" in msg and "1 unexpected: aggregator.linear.biasX" in msg
    assert "184 more" in msg  # the first five are named, the rest counted
    assert msg.endswith("or a model.safetensors megaloc-train wrote")  # what to do


def test_wrong_shape_is_listed(tmp_path, fill_rule_weights):
    sd = load_state_dict(fill_rule_weights)
    sd["aggregator.linear.bias"] = torch.zeros(10)
    path = tmp_path / "shape.pt"
    torch.save(sd, path)
    with pytest.raises(WeightsError, match=r"1 mis-shaped: aggregator.linear.bias \(10,\)"):
        load_megaloc(path)


def test_pickle_with_objects_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": {"x": torch.zeros(1)}, "obj": object()}, path)
    with pytest.raises(WeightsError, match="weights_only"):
        load_state_dict(path)


def test_a_text_file_named_pt_says_what_it_is_not(tmp_path):
    path = tmp_path / "bad.pt"
    path.write_text("hello\n")
    with pytest.raises(WeightsError, match=r"\(\w+: .*\); it is not a PyTorch checkpoint"):
        load_state_dict(path)


def test_unknown_suffix(tmp_path):
    path = tmp_path / "weights.bin"
    path.write_bytes(b"0")
    with pytest.raises(WeightsError, match="unknown weights format"):
        load_state_dict(path)


def test_a_link_to_a_blob_keeps_the_format_of_the_name_given(tmp_path, monkeypatch):
    """A Hugging Face snapshot path links ``model.safetensors`` to a blob without suffix."""
    snap = tmp_path / "hub" / "models--gberton--MegaLoc" / "snapshots" / "rev1"
    blobs = tmp_path / "hub" / "models--gberton--MegaLoc" / "blobs"
    snap.mkdir(parents=True)
    blobs.mkdir()
    save_file({"x": torch.ones(3)}, str(blobs / "0b9a3f"))
    (snap / "model.safetensors").symlink_to("../../blobs/0b9a3f")
    for weights in (snap / "model.safetensors", None):
        if weights is None:  # the same link through $MEGALOC_WEIGHTS
            monkeypatch.setenv(ENV_VAR, str(snap / "model.safetensors"))
        info = resolve_weights(weights)
        assert info.path.name == "model.safetensors"
        assert load_state_dict(info.path)["x"].tolist() == [1.0, 1.0, 1.0]
    (blobs / "0b9a3f").write_bytes(b"garbage")  # a damaged cached file: reused until deleted
    with pytest.raises(WeightsError, match=r"delete .* from the Hugging Face cache") as err:
        load_state_dict(snap / "model.safetensors")
    assert str(blobs / "0b9a3f") in str(err.value)


def test_a_folder_or_an_empty_path_as_weights_is_said_so(tmp_path, monkeypatch):
    with pytest.raises(WeightsError, match="is a folder: give the checkpoint file in it"):
        resolve_weights(tmp_path)
    monkeypatch.setenv(ENV_VAR, str(tmp_path))
    with pytest.raises(WeightsError, match=f"from {ENV_VAR}\\) is a folder"):
        resolve_weights()
    with pytest.raises(WeightsError, match="--weights is empty"):  # not a silent fallback
        resolve_weights("")


def test_offline_without_weights_gives_one_clear_message(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    env.update(HF_HUB_OFFLINE="1", HF_HOME=str(tmp_path / "hf"))
    code = "from megaloc_sfm.weights import resolve_weights; resolve_weights()"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode != 0 and "--weights" in out.stderr and ENV_VAR in out.stderr


def _cli_env(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
    env.update(HF_HUB_OFFLINE="1", HF_HOME=str(tmp_path / "hf"))
    return env


def test_cli_without_weights_exits_2_without_traceback(tmp_path, data_dir):
    cmd = [
        sys.executable,
        "-m",
        "megaloc_sfm.cli.extract",
        "--images",
        str(data_dir / "sacre_coeur"),
    ]
    cmd += ["--output", str(tmp_path / "d.h5")]
    out = subprocess.run(cmd, env=_cli_env(tmp_path), capture_output=True, text=True)
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert "--weights" in out.stderr and ENV_VAR in out.stderr
    assert not (tmp_path / "d.h5").exists()


def test_cli_loads_wrapped_pth(tmp_path, data_dir, fill_rule_weights):
    sd = load_state_dict(fill_rule_weights)
    path = tmp_path / "wrapped.pth"
    torch.save({"model": {f"module.{k}": v for k, v in sd.items()}}, path)
    del sd
    images = tmp_path / "images"
    images.mkdir()
    (images / "a.jpg").write_bytes(
        (data_dir / "sacre_coeur" / "03903474_1471484089.jpg").read_bytes()
    )
    cmd = [sys.executable, "-m", "megaloc_sfm.cli.extract", "--images", str(images)]
    cmd += ["--output", str(tmp_path / "d.h5"), "--weights", str(path), "--conf", "megaloc-168"]
    out = subprocess.run(cmd, env=_cli_env(tmp_path), capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    from megaloc_sfm.io.h5 import read_attrs, read_descriptors

    names, desc = read_descriptors(tmp_path / "d.h5")
    assert names == ["a.jpg"] and desc.shape == (1, 8448)
    assert str(path.resolve()) in str(read_attrs(tmp_path / "d.h5"))


def test_weights_hash_is_read_once_per_file_version(tmp_path, monkeypatch):
    import megaloc_sfm.weights as w

    monkeypatch.setenv(w.CACHE_ENV, str(tmp_path / "cache"))
    f = tmp_path / "model.safetensors"
    f.write_bytes(b"first version")
    reads = []
    real = w.sha256_file
    monkeypatch.setattr(w, "sha256_file", lambda p: reads.append(p) or real(p))
    first = w.file_sha256(f)
    assert first == hashlib.sha256(b"first version").hexdigest()
    assert w.file_sha256(f) == first and len(reads) == 1  # remembered: not read again
    assert w.resolve_weights(f).sha256 == first and len(reads) == 1
    f.write_bytes(b"second version!")  # another size (and mtime): read again
    assert w.file_sha256(f) == hashlib.sha256(b"second version!").hexdigest()
    assert len(reads) == 2
    st = f.stat()
    f.write_bytes(b"third  version!")  # same size, mtime restored: taken as unchanged
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert w.file_sha256(f) == hashlib.sha256(b"second version!").hexdigest()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # touched: read again
    assert w.file_sha256(f) == hashlib.sha256(b"third  version!").hexdigest()
    assert len(reads) == 3


def test_weights_hash_cache_that_is_corrupt_or_unwritable_is_only_a_cost(tmp_path, monkeypatch):
    import megaloc_sfm.weights as w

    f = tmp_path / "model.safetensors"
    f.write_bytes(b"weights")
    digest = hashlib.sha256(b"weights").hexdigest()
    cache = tmp_path / "cache"
    monkeypatch.setenv(w.CACHE_ENV, str(cache))
    cache.mkdir()
    w.hash_cache_file().write_text("{not json")
    assert w.file_sha256(f) == digest
    assert json.loads(w.hash_cache_file().read_text())[str(f.resolve())]["sha256"] == digest
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(w.CACHE_ENV, str(blocker / "sub"))  # cannot be created
    assert w.file_sha256(f) == digest
    monkeypatch.delenv(w.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert w.hash_cache_file() == tmp_path / "xdg" / "megaloc_sfm" / "weights-sha256.json"
