"""File layouts on hand-made files: pairs files, the descriptor file (names, several files,
fingerprints) and what a torchrun rank counts as done beside a merged file."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import unit, write_h5

from megaloc_sfm.extract_plan import pending
from megaloc_sfm.io.h5 import (
    FINGERPRINT_KEYS,
    DescriptorFileError,
    list_names,
    read_descriptors,
    read_fingerprints,
    write_entries,
)
from megaloc_sfm.io.pairs import PairsFileError, read_pairs

# ----------------------------------------------------------------------------- pairs files


def test_read_pairs_skips_comments_and_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "pairs.txt"
    path.write_text("# written by hand\na.jpg b.jpg\n\n   \n  c.jpg   d.jpg  \n#x.jpg y.jpg\n")
    assert read_pairs(path) == [("a.jpg", "b.jpg"), ("c.jpg", "d.jpg")]


@pytest.mark.parametrize("line", ["a.jpg b.jpg c.jpg", "a.jpg"])
def test_read_pairs_refuses_a_line_that_is_not_two_names(tmp_path: Path, line: str) -> None:
    path = tmp_path / "pairs.txt"
    path.write_text(f"# header\na.jpg b.jpg\n{line}\n")
    with pytest.raises(PairsFileError) as err:
        read_pairs(path)
    assert str(err.value) == f"{path}:3: expected 'name_a name_b', got {line!r}"


# ----------------------------------------------------------------------------- descriptor files


def test_list_names_is_sorted_not_in_hdf5_walk_order(tmp_path: Path) -> None:
    names = ["a/x.jpg", "a.jpg", "a-b.jpg"]
    path = write_h5(tmp_path / "f.h5", dict(zip(names, unit(3, 8), strict=True)))
    walked: list[str] = []

    def visit(name: str) -> None:
        if name.endswith("/global_descriptor"):
            walked.append(name.rsplit("/", 1)[0])

    with h5py.File(path, "r") as fd:
        fd.visit(visit)
    # HDF5 walks group "a" (and a/x.jpg under it) before "a-b.jpg": not the sorted order
    assert walked == ["a/x.jpg", "a-b.jpg", "a.jpg"]
    assert list_names(path) == ["a-b.jpg", "a.jpg", "a/x.jpg"] == sorted(names)
    assert read_descriptors(path)[0] == ["a-b.jpg", "a.jpg", "a/x.jpg"]


def test_a_name_in_several_files_is_one_image_if_its_copies_agree(tmp_path: Path) -> None:
    """As megaloc-pairs reads --descriptors / --db-descriptors lists (e.g. shards, or shards
    and their merged file): equal copies are one image, differing ones are refused."""
    x = unit(4, 8, seed=1)
    one = write_h5(tmp_path / "one.h5", {"same.jpg": x[0], "only1.jpg": x[1]})
    two = write_h5(tmp_path / "two.h5", {"same.jpg": x[0] + 1e-6, "only2.jpg": x[3]})
    names, got = read_descriptors([one, two])
    assert names == ["only1.jpg", "only2.jpg", "same.jpg"]
    np.testing.assert_array_equal(got, x[[1, 3, 0]])  # the first file's copy
    half = write_h5(tmp_path / "half.h5", {"same.jpg": x[0]}, half=True)
    assert read_descriptors([half, one], ["same.jpg", "only1.jpg"])[0] == ["same.jpg", "only1.jpg"]
    other = write_h5(tmp_path / "other.h5", {"same.jpg": x[2]})
    with pytest.raises(DescriptorFileError, match=r"'same\.jpg' is in .*one\.h5 and .*other"):
        read_descriptors([one, other])


def test_replacing_an_entry_without_a_fingerprint_drops_the_old_one(tmp_path: Path) -> None:
    x = unit(2, 8, seed=2)
    path = tmp_path / "f.h5"
    stamp = {FINGERPRINT_KEYS[0]: [1234, 99], FINGERPRINT_KEYS[1]: [10**18, 7]}
    with h5py.File(path, "w") as fd:
        assert write_entries(fd, ["a.jpg", "b.jpg"], x, group_attrs=stamp) == 2
    assert read_fingerprints(path) == {"a.jpg": (1234, 10**18), "b.jpg": (99, 7)}
    with h5py.File(path, "a") as fd:
        # without replace an existing entry is left as it is, fingerprint included
        assert write_entries(fd, ["a.jpg"], x[1:]) == 0
    assert read_fingerprints(path)["a.jpg"] == (1234, 10**18)
    np.testing.assert_array_equal(read_descriptors(path, ["a.jpg"])[1][0], x[0])
    with h5py.File(path, "a") as fd:
        # another tool's descriptor (no fingerprint): the old one would vouch for it
        assert write_entries(fd, ["a.jpg"], x[1:], replace=True) == 1
    assert read_fingerprints(path) == {"b.jpg": (99, 7)}
    with h5py.File(path, "r") as fd:
        assert not any(k in fd["a.jpg"].attrs for k in FINGERPRINT_KEYS)
    np.testing.assert_array_equal(read_descriptors(path, ["a.jpg"])[1][0], x[1])


# ---------------------------------------------------------------- a rank and its merged file


def _stamped(path: Path, prints: dict[str, tuple[int, int]]) -> Path:
    names = sorted(prints)
    with h5py.File(path, "w") as fd:
        write_entries(
            fd,
            names,
            unit(len(names), 8),
            group_attrs={
                FINGERPRINT_KEYS[0]: [prints[n][0] for n in names],
                FINGERPRINT_KEYS[1]: [prints[n][1] for n in names],
            },
        )
    return path


def test_the_rank_file_records_win_over_the_merged_file(tmp_path: Path) -> None:
    """A rank's own file is written after the merged one it completes: where both hold a
    name, the rank file's fingerprint says whether the image changed since."""
    old, new = (100, 1_000), (120, 2_000)
    current = {"fresh.jpg": new, "stale.jpg": new, "merged_only.jpg": new, "new.jpg": new}
    # fresh.jpg: described again into the rank file after the merge (merged: the old image)
    # stale.jpg: the merged file saw the new image, the rank file still the old one
    merged = _stamped(tmp_path / "feats.h5", {"fresh.jpg": old, "stale.jpg": new,
                                              "merged_only.jpg": new})  # fmt: skip
    shard = _stamped(tmp_path / "feats.rank0-of-2.h5", {"fresh.jpg": new, "stale.jpg": old})
    names = sorted(current)
    got = pending(shard, tmp_path, names, merged=merged, current=current)
    assert got == ["new.jpg", "stale.jpg"]
    # without the merged file its names are to do as well
    assert pending(shard, tmp_path, names, current=current) == [
        "merged_only.jpg",
        "new.jpg",
        "stale.jpg",
    ]


def test_copies_computed_in_bf16_may_differ_by_its_rounding(tmp_path: Path) -> None:
    """Two bf16 extractions of one image differ by about 1e-3 (batch composition): one image;
    float32 copies that far apart are two different descriptors."""
    x = unit(2, 8, seed=5)
    noise = np.full(8, 1e-3, np.float32)
    files = {}
    for name, precision, vec in (("a", "bf16", x[0]), ("b", "bf16", x[0] + noise),
                                 ("c", "fp32", x[0]), ("d", "fp32", x[0] + noise)):  # fmt: skip
        files[name] = write_h5(tmp_path / f"{name}.h5", {"same.jpg": vec, f"{name}.jpg": x[1]})
        with h5py.File(files[name], "a") as fd:
            fd.attrs["precision"], fd.attrs["dtype"] = precision, "float32"
    assert read_descriptors([files["a"], files["b"]])[0] == ["a.jpg", "b.jpg", "same.jpg"]
    assert len(read_descriptors([files["c"], files["b"]])[0]) == 3  # one of them bf16
    with pytest.raises(DescriptorFileError, match="different descriptors"):
        read_descriptors([files["c"], files["d"]])
