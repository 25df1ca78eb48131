"""Image search and decoding on real photos: formats, names, corrupt files."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from megaloc_sfm.io.images import ImageListError, ImageReadError, list_images, read_image

PHOTO = "sacre_coeur/02928139_3448003521.jpg"


@pytest.fixture()
def photo(data_dir: Path) -> np.ndarray:
    """A real photo, cropped small, RGB uint8 (decoded by OpenCV, not by read_image)."""
    bgr = cv2.imread(str(data_dir / PHOTO), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(bgr[100:260, 50:290, ::-1])


def test_read_jpeg_matches_opencv(data_dir: Path) -> None:
    img = read_image(data_dir / PHOTO)
    ref = cv2.imread(str(data_dir / PHOTO))[..., ::-1]
    assert img.dtype == np.uint8 and img.shape == ref.shape
    # two JPEG decoders (libjpeg-turbo in both, possibly different IDCT settings)
    assert np.abs(img.astype(int) - ref).mean() < 1.0


def test_formats_convert_to_rgb8(tmp_path: Path, photo: np.ndarray) -> None:
    gray = photo[..., 1]
    Image.fromarray(photo).save(tmp_path / "rgb.png")
    Image.fromarray(gray).save(tmp_path / "gray.png")
    alpha = np.full(gray.shape, 7, np.uint8)
    Image.fromarray(np.dstack([photo, alpha])).save(tmp_path / "rgba.PNG")
    Image.fromarray(np.dstack([gray, gray])).convert("LA").save(tmp_path / "la.png")
    cv2.imwrite(str(tmp_path / "gray16.png"), gray.astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "rgb16.png"), photo[..., ::-1].astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "rgb16.tif"), photo[..., ::-1].astype(np.uint16) * 257)
    Image.fromarray(photo).save(tmp_path / "lossless.webp", lossless=True)
    Image.fromarray(photo).save(tmp_path / "a.bmp")
    pal = Image.fromarray(photo).quantize(64)
    pal.save(tmp_path / "palette.png")
    pal_rgb = np.asarray(pal.convert("RGB"))

    gray3 = np.repeat(gray[..., None], 3, axis=2)
    expected = {
        "rgb.png": photo,
        "gray.png": gray3,
        "rgba.PNG": photo,
        "la.png": gray3,
        "gray16.png": gray3,
        "rgb16.png": photo,
        "rgb16.tif": photo,
        "lossless.webp": photo,
        "a.bmp": photo,
        "palette.png": pal_rgb,
    }
    for name, ref in expected.items():
        img = read_image(tmp_path / name)
        assert img.dtype == np.uint8 and img.shape == photo.shape, name
        assert img.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(img, ref, err_msg=name)
    # a 16-bit image using the full range is scaled, not clipped
    ramp = np.linspace(0, 65535, 256 * 4, dtype=np.uint16).reshape(4, 256)
    cv2.imwrite(str(tmp_path / "ramp16.png"), ramp)
    img = read_image(tmp_path / "ramp16.png")
    np.testing.assert_array_equal(img[..., 0], np.rint(ramp / 257.0).astype(np.uint8))


def test_exif_orientation(tmp_path: Path, photo: np.ndarray) -> None:
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    Image.fromarray(photo).save(tmp_path / "rot.jpg", exif=exif.tobytes(), quality=95)
    upright = read_image(tmp_path / "rot.jpg")
    stored = read_image(tmp_path / "rot.jpg", exif_orientation=False)
    assert stored.shape == photo.shape
    assert upright.shape == (photo.shape[1], photo.shape[0], 3)
    np.testing.assert_array_equal(upright, np.rot90(stored, k=-1))


def test_corrupt_files_are_named(tmp_path: Path, data_dir: Path) -> None:
    (tmp_path / "text.jpg").write_text("not an image\n")
    data = (data_dir / PHOTO).read_bytes()
    (tmp_path / "truncated.jpg").write_bytes(data[: len(data) // 3])
    (tmp_path / "empty.png").write_bytes(b"")
    for name in ("text.jpg", "truncated.jpg", "empty.png", "missing.jpg"):
        with pytest.raises(ImageReadError, match=re.escape(name)) as err:
            read_image(tmp_path / name)
        assert str(err.value).count(name) == 1, err.value  # named once, not repeated


def test_list_images_recursive_any_case(tmp_path: Path, data_dir: Path) -> None:
    src = data_dir / PHOTO
    for rel in ("b.JPG", "a/c.jpeg", "a/b/d.Png", "z.TIFF", "e.webp", "f.bmp", "g.tif"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, tmp_path / rel)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "a" / "model.h5").write_text("x")
    names = list_images(tmp_path)
    assert names == sorted(["b.JPG", "a/c.jpeg", "a/b/d.Png", "z.TIFF", "e.webp", "f.bmp", "g.tif"])
    assert all("\\" not in n for n in names)


def test_image_list_restricts(tmp_path: Path, data_dir: Path) -> None:
    for rel in ("x/1.jpg", "x/2.jpg", "3.jpg"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(data_dir / PHOTO, tmp_path / rel)
    lst = tmp_path / "list.txt"
    lst.write_text("# chosen\n3.jpg\n\nx/2.jpg  \n")
    assert list_images(tmp_path, lst) == ["3.jpg", "x/2.jpg"]
    assert list_images(tmp_path, ["./x/1.jpg"]) == ["x/1.jpg"]
    lst.write_text("3.jpg\nx/9.jpg\n")
    with pytest.raises(ImageListError, match=r"x/9\.jpg"):
        list_images(tmp_path, lst)
    with pytest.raises(ImageListError, match="not found"):
        list_images(tmp_path, tmp_path / "nolist.txt")


def test_whitespace_names_refused(tmp_path: Path, data_dir: Path) -> None:
    for rel in ("ok.jpg", "my photo.jpg", "sub dir/a.jpg", "tab\tname.png"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(data_dir / PHOTO, tmp_path / rel)
    with pytest.raises(ImageListError) as err:
        list_images(tmp_path)
    msg = str(err.value)
    assert "3 image name(s)" in msg
    for bad in ("my photo.jpg", "sub dir/a.jpg", "tab\\tname.png"):
        assert bad in msg
    assert "'ok.jpg'" not in msg


def test_empty_or_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(ImageListError, match="no image found"):
        list_images(tmp_path)
    with pytest.raises(ImageListError, match="not found"):
        list_images(tmp_path / "nope")


def test_image_list_from_a_pipe(tmp_path: Path, data_dir: Path) -> None:
    """``--image-list <(ls ...)`` is a pipe (/dev/fd/N), not a regular file: it is read."""
    import os
    import threading

    for n in ("a.jpg", "b.jpg", "c.jpg"):
        shutil.copy(data_dir / PHOTO, tmp_path / n)
    fifo = tmp_path / "list.fifo"
    os.mkfifo(fifo)

    def feed() -> None:
        with open(fifo, "w") as f:
            f.write("c.jpg\na.jpg\n")

    t = threading.Thread(target=feed)
    t.start()
    try:
        assert list_images(tmp_path, fifo) == ["a.jpg", "c.jpg"]
    finally:
        t.join(timeout=10)
    with pytest.raises(ImageListError, match="is a folder"):
        list_images(tmp_path, tmp_path)
    with pytest.raises(ImageListError, match=r"cannot read the image list .*bin"):
        (tmp_path / "list.bin").write_bytes(b"\xff\xfe\x00bad")
        list_images(tmp_path, tmp_path / "list.bin")
    with pytest.raises(ImageListError, match="image list not found"):
        list_images(tmp_path, tmp_path / "none.txt")


def test_names_a_pairs_file_cannot_hold_are_refused(tmp_path: Path, data_dir: Path) -> None:
    """A leading '#' reads as a comment in pairs files; non-UTF-8 bytes cannot be stored."""
    import os

    shutil.copy(data_dir / PHOTO, tmp_path / "ok.jpg")
    shutil.copy(data_dir / PHOTO, tmp_path / "#1.jpg")
    with pytest.raises(ImageListError, match=r"1 image name\(s\) .* start with '#'.*'#1\.jpg'"):
        list_images(tmp_path)
    (tmp_path / "#1.jpg").unlink()
    latin1 = os.path.join(os.fsencode(tmp_path), b"caf\xe9.jpg")  # a Latin-1 file name
    shutil.copy(data_dir / PHOTO, latin1)
    with pytest.raises(ImageListError, match=r"not valid UTF-8.*caf\\udce9\.jpg"):
        list_images(tmp_path)
    shutil.copy(data_dir / PHOTO, tmp_path / "#1.jpg")
    shutil.copy(data_dir / PHOTO, tmp_path / "a b.jpg")
    with pytest.raises(ImageListError) as err:  # every kind in one message: one rename round
        list_images(tmp_path)
    msg = str(err.value)
    assert "'a b.jpg'" in msg and "'#1.jpg'" in msg and "caf\\udce9.jpg" in msg
    for name in (latin1, tmp_path / "#1.jpg", tmp_path / "a b.jpg"):
        os.unlink(name)
    assert list_images(tmp_path) == ["ok.jpg"]


def test_image_list_names_are_made_relative(tmp_path: Path, data_dir: Path) -> None:
    root = tmp_path / "imgs"
    (root / "x").mkdir(parents=True)
    shutil.copy(data_dir / PHOTO, root / "x" / "1.jpg")
    shutil.copy(data_dir / PHOTO, tmp_path / "outside.jpg")
    # an absolute path inside the folder, and a path through "..", name the same image
    assert list_images(root, [str(root / "x" / "1.jpg"), "x/../x/1.jpg"]) == ["x/1.jpg"]
    for bad in (str(tmp_path / "outside.jpg"), "../outside.jpg"):
        with pytest.raises(ImageListError, match=r"outside\.jpg.*(not under|outside) the image"):
            list_images(root, [bad])


def test_a_symlink_loop_is_searched_once(tmp_path: Path, data_dir: Path) -> None:
    for n in ("a.jpg", "sub/b.jpg"):
        (tmp_path / n).parent.mkdir(exist_ok=True)
        shutil.copy(data_dir / PHOTO, tmp_path / n)
    (tmp_path / "sub" / "loop").symlink_to("..")
    elsewhere = tmp_path.parent / f"{tmp_path.name}-linked"
    elsewhere.mkdir()
    shutil.copy(data_dir / PHOTO, elsewhere / "c.jpg")
    (tmp_path / "linked").symlink_to(elsewhere)  # a linked folder outside is still followed
    assert list_images(tmp_path) == ["a.jpg", "linked/c.jpg", "sub/b.jpg"]
