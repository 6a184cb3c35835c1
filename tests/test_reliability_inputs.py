"""The catalogue of bad inputs (docs/RELIABILITY.md): photo folders and image files.

Every file here is made by the test: copies of the example photos, re-encoded, rotated,
truncated, renamed.  Each test checks the message (it names the file), the exit code where
the run stops, and the warning where it goes on.
"""
import logging
import os
import shutil
import struct
import zlib

import cv2
import numpy as np
import pytest

from cider_pipeline import sfm, workspace
from cider_pipeline.io.images import needs_normalising, plain_image_size, read_image, write_image

from conftest import EXAMPLE, one_line_error, run, shared_data

TEMPLE6 = [f"templeSR{i:04d}.png" for i in range(6, 12)]  # six neighbouring views that register


def noise(path, w=96, h=72, seed=0):
    rng = np.random.default_rng(seed)
    write_image(path, rng.integers(0, 255, (h, w, 3), dtype=np.uint8))


def jpeg_with_orientation(rgb_stored, orientation):
    """JPEG bytes of ``rgb_stored`` with an EXIF APP1 segment holding only the orientation tag."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb_stored, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    b = buf.tobytes()
    tiff = (b"II*\0" + struct.pack("<I", 8) + struct.pack("<H", 1)
            + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0))
    payload = b"Exif\0\0" + tiff
    return b[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + b[2:]


def palette_png(index, palette):
    """A palette PNG (colour type 3) written by hand: OpenCV cannot write one."""
    h, w = index.shape

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    raw = b"".join(b"\0" + row.astype(np.uint8).tobytes() for row in index)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0))
            + chunk(b"PLTE", palette.astype(np.uint8).tobytes()) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


@pytest.fixture
def warnings_(caplog):
    with caplog.at_level(logging.WARNING, logger="cider"):
        yield caplog


# --- photo folders --------------------------------------------------------------------------

def test_nested_folders_are_ignored_with_a_warning(tmp_path, warnings_):
    d = tmp_path / "photos"
    (d / "sub").mkdir(parents=True)
    for i in range(3):
        noise(d / f"{i}.png", seed=i)
    noise(d / "sub" / "deep.png", seed=9)
    good, bad = sfm.list_images(d)
    assert good == ["0.png", "1.png", "2.png"] and bad == []
    assert "ignoring the subfolder" in warnings_.text and "sub" in warnings_.text
    # photos only in subfolders: the error says where they are
    e = tmp_path / "trip"
    (e / "day1").mkdir(parents=True)
    noise(e / "day1" / "a.png")
    code, out = run("sfm", e, tmp_path / "out")
    assert code == 1
    line = one_line_error(out)
    assert "no images" in line and "subfolders (day1)" in line


def test_symlinks_are_followed_and_broken_ones_skipped(tmp_path, warnings_):
    store, d = tmp_path / "store", tmp_path / "photos"
    store.mkdir()
    d.mkdir()
    for i in range(3):
        noise(store / f"{i}.png", seed=i)
        os.symlink(store / f"{i}.png", d / f"{i}.png")
    os.symlink(tmp_path / "gone.png", d / "gone.png")
    good, bad = sfm.list_images(d)
    assert good == ["0.png", "1.png", "2.png"]
    assert [b["name"] for b in bad] == ["gone.png"] and "broken symbolic link" in bad[0]["reason"]
    assert "gone.png" in warnings_.text
    # the photo folder itself may be a link
    os.symlink(d, tmp_path / "link")
    assert sfm.list_images(tmp_path / "link")[0] == good


def test_names_with_spaces_and_non_ascii_characters(tmp_path):
    d = tmp_path / "my photos"
    d.mkdir()
    names = ["Café 1.png", "ñandú 2.png", "東京 3.png"]
    for i, s in enumerate(names):
        noise(d / s, seed=i)
    good, _ = sfm.list_images(d)
    assert good == sorted(names)
    # COLMAP reads them under these names (the full SfM run with such names is in
    # test_awkward_photos_give_one_consistent_workspace)
    sfm.prepare_photos(d, tmp_path / "colmap", good)
    assert sorted(os.listdir(tmp_path / "colmap")) == sorted(names)
    for s in names:
        assert np.array_equal(read_image(tmp_path / "colmap" / s), read_image(d / s))


def test_names_differing_only_in_case_or_extension(tmp_path, warnings_):
    d = tmp_path / "photos"
    d.mkdir()
    for i, s in enumerate(["IMG_1.jpg", "img_1.JPG", "IMG_1.png", "IMG_2.jpg", "IMG_3.jpg"]):
        noise(d / s, seed=i)
    good, bad = sfm.list_images(d)
    assert good == ["IMG_1.jpg", "IMG_2.jpg", "IMG_3.jpg"]
    assert sorted(b["name"] for b in bad) == ["IMG_1.png", "img_1.JPG"]
    for b in bad:
        assert "same name as IMG_1.jpg but for case or extension" in b["reason"]
        assert b["name"] in b["reason"]
    assert "img_1.JPG" in warnings_.text and "IMG_1.png" in warnings_.text


# --- image files ----------------------------------------------------------------------------

@pytest.mark.parametrize("damage", ["truncated_jpeg", "truncated_png", "zero_bytes", "garbage"])
def test_corrupt_truncated_and_empty_images_are_skipped(tmp_path, damage, warnings_):
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(3):
        noise(d / f"{i}.png", seed=i)
    img = read_image(EXAMPLE / TEMPLE6[0])
    ok, jpg = cv2.imencode(".jpg", img)
    png = (EXAMPLE / TEMPLE6[0]).read_bytes()
    name, data = {"truncated_jpeg": ("bad.jpg", jpg.tobytes()[: len(jpg) // 2]),
                  "truncated_png": ("bad.png", png[: len(png) // 2]),
                  "zero_bytes": ("bad.jpg", b""),
                  "garbage": ("bad.png", b"\x89PNG\r\n\x1a\n" + bytes(50))}[damage]
    (d / name).write_bytes(data)
    good, bad = sfm.list_images(d)
    assert good == ["0.png", "1.png", "2.png"]
    assert [b["name"] for b in bad] == [name] and str(d / name) in bad[0]["reason"]
    assert f"skipping {d / name}" in warnings_.text
    # with too few left the run stops, naming the folder, exit 1, no traceback
    (d / "2.png").unlink()
    code, out = run("sfm", d, tmp_path / "out")
    assert code == 1 and "only 2 usable image(s) of 3" in one_line_error(out)


def test_sixteen_bit_gray_rgba_and_palette_images_are_normalised(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    rgb = read_image(EXAMPLE / TEMPLE6[0])[:96, :128]
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(d / "plain.png"), bgr)
    cv2.imwrite(str(d / "plain.jpg"), bgr)
    cv2.imwrite(str(d / "deep.png"), bgr.astype(np.uint16) * 257)
    cv2.imwrite(str(d / "gray.png"), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(d / "gray.jpg"), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(d / "alpha.png"), cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA))
    cv2.imwrite(str(d / "other.bmp"), bgr)
    idx = (np.arange(96 * 128).reshape(96, 128) % 7).astype(np.uint8)
    pal = np.array([[i * 30, 255 - i * 30, (i * 70) % 256] for i in range(7)])
    (d / "palette.png").write_bytes(palette_png(idx, pal))
    why = {p.name: needs_normalising(p) for p in sorted(d.iterdir())}
    assert why == {"plain.png": None, "plain.jpg": None, "deep.png": "16-bit PNG",
                   "gray.png": "grayscale PNG", "gray.jpg": "grayscale JPEG", "alpha.png": "RGBA PNG",
                   "palette.png": "palette PNG", "other.bmp": ".bmp format"}
    assert np.array_equal(read_image(d / "palette.png"), pal[idx])  # what every stage reads
    for p in sorted(d.iterdir()):  # plain files' sizes from the header, the others' by decoding
        assert (plain_image_size(p) is None) == (why[p.name] is not None), p.name
        assert workspace.image_size(p) == read_image(p).shape[1::-1] == (128, 96), p.name
    names = sorted(why)
    rewritten = sfm.prepare_photos(d, tmp_path / "colmap", names)
    assert set(rewritten) == {s for s, w in why.items() if w}
    for s in names:  # what COLMAP gets is 8-bit 3-channel and decodes to what depth and fusion read
        out = tmp_path / "colmap" / s
        assert os.path.islink(out) == (why[s] is None)
        raw = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint8 and raw.ndim == 3 and raw.shape[2] == 3, s
        assert needs_normalising(out) in (None, ".bmp format")
        diff = np.abs(read_image(out).astype(int) - read_image(d / s).astype(int))
        assert diff.max() <= (4 if s.endswith(".jpg") else 0), s  # JPEG re-encoded at quality 100


def test_cmyk_jpeg_is_detected_from_its_header(tmp_path):
    # no CMYK encoder is available offline (OpenCV writes none): patch the component count of
    # the frame header of a real JPEG and check it is sent to normalisation as CMYK
    ok, buf = cv2.imencode(".jpg", np.zeros((64, 64, 3), np.uint8))
    b = bytearray(buf.tobytes())
    sof = b.index(b"\xff\xc0")
    assert b[sof + 9] == 3
    b[sof + 9] = 4
    (tmp_path / "cmyk.jpg").write_bytes(bytes(b))
    assert needs_normalising(tmp_path / "cmyk.jpg") == "CMYK JPEG"


def test_exif_orientation_is_read_upright(tmp_path):
    rgb = read_image(EXAMPLE / TEMPLE6[0])[:96, :128]
    for orientation, stored in [(6, cv2.rotate(rgb, cv2.ROTATE_90_COUNTERCLOCKWISE)),
                                (8, cv2.rotate(rgb, cv2.ROTATE_90_CLOCKWISE)),
                                (3, cv2.rotate(rgb, cv2.ROTATE_180))]:
        p = tmp_path / f"o{orientation}.jpg"
        p.write_bytes(jpeg_with_orientation(stored, orientation))
        assert needs_normalising(p) == f"EXIF orientation {orientation}"
        up = read_image(p)
        assert up.shape == rgb.shape
        assert plain_image_size(p) is None and workspace.image_size(p) == (128, 96)  # upright
        assert np.abs(up.astype(int) - rgb).mean() < 3
        sfm.prepare_photos(tmp_path, tmp_path / "colmap", [p.name])
        q = tmp_path / "colmap" / p.name
        assert needs_normalising(q) is None  # no tag left: every reader sees it upright
        diff = np.abs(read_image(q).astype(int) - up)
        assert diff.mean() < 0.5 and diff.max() <= 4  # re-encoded at JPEG quality 100


def test_awkward_photos_give_one_consistent_workspace(tmp_path):
    """Real SfM on six views: one rotated phone-style (EXIF orientation 6), one 16-bit, one
    grayscale, names with spaces and non-ASCII, plus a tiny image, a truncated one and an
    extension duplicate that are skipped.  Before normalisation COLMAP saw the rotated photo
    sideways and the run failed on its size."""
    d = tmp_path / "phone photos"
    d.mkdir()
    imgs = [read_image(EXAMPLE / s) for s in TEMPLE6]
    bgr = [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in imgs]
    names = ["01 façade.png", "02 rotated.jpg", "03 deep.png", "04 gray.png", "05 ñ.png", "06.png"]
    cv2.imwrite(str(d / names[0]), bgr[0])
    (d / names[1]).write_bytes(jpeg_with_orientation(cv2.rotate(imgs[1], cv2.ROTATE_90_COUNTERCLOCKWISE), 6))
    cv2.imwrite(str(d / names[2]), bgr[2].astype(np.uint16) * 257)
    cv2.imwrite(str(d / names[3]), cv2.cvtColor(bgr[3], cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(d / names[4]), bgr[4])
    cv2.imwrite(str(d / names[5]), bgr[5])
    noise(d / "tiny.png", 40, 30)
    (d / "cut.jpg").write_bytes((d / names[1]).read_bytes()[:3000])
    cv2.imwrite(str(d / "06.tif"), bgr[5])  # the same photo again
    out = tmp_path / "out"
    code, text = run("sfm", d, out, "--sfm-preset", "fast", "--max-image-size", 640, "--num-threads", 2)
    assert code == 0, text
    for s in ("tiny.png", "cut.jpg", "06.tif"):
        assert s in text  # each skipped file is named in a warning
    assert "6 of 9 images registered" in text
    views = workspace.load_views(out)
    assert sorted(v.name for v in views) == sorted(names)
    sizes = {workspace.image_size(v.image_path) for v in views}
    for v in views:  # every workspace image has the size of its camera
        assert workspace.image_size(v.image_path) == (v.camera.width, v.camera.height), v.name
    # all landscape (undistortion crops a little): COLMAP saw the rotated photo upright, as depth does
    assert all(w > h and w > 560 for w, h in sizes), sizes
    rot = next(v for v in views if v.name == names[1])
    up = cv2.resize(read_image(rot.image_path), (640, 480)).astype(float).ravel()
    assert np.corrcoef(up, imgs[1].astype(float).ravel())[0, 1] > 0.8
    code, text = run("depth", out, "--method", "planesweep", "--max-size", 96, "--num-depths", 8,
                     "--num-views", 3)
    assert code == 0 and "depth: 6 views computed, 0 up to date" in text, text
    assert len(list((out / "depth").glob("*_depth.pfm"))) == 6


def test_tiny_images_are_skipped_and_huge_ones_shrunk(tmp_path, warnings_):
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(3):
        noise(d / f"{i}.png", seed=i)
    noise(d / "tiny.png", 63, 40)
    strip = np.zeros((40, 8200, 3), np.uint8)
    strip[:, ::2] = 255
    write_image(d / "huge.png", strip)
    good, bad = sfm.list_images(d)
    assert good == ["0.png", "1.png", "2.png", "huge.png"]
    assert [b["name"] for b in bad] == ["tiny.png"] and "too small (63x40)" in bad[0]["reason"]
    rewritten = sfm.prepare_photos(d, tmp_path / "colmap", good)
    assert list(rewritten) == ["huge.png"] and "8200x40 is larger than 8000" in rewritten["huge.png"]
    assert workspace.image_size(tmp_path / "colmap" / "huge.png") == (8000, 39)
    assert "huge.png is 8200x40; shrunk to 8000x39" in warnings_.text


def test_mixed_sizes_with_a_single_camera_are_an_error(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(3):
        noise(d / f"{i}.png", seed=i)
    noise(d / "3.png", 128, 96)
    code, out = run("sfm", d, tmp_path / "out", "--single-camera")
    assert code == 1
    line = one_line_error(out)
    assert "3.png: is 128x96 but 0.png is 96x72" in line and "--single-camera" in line
    assert not (tmp_path / "out" / "sparse").exists()


@pytest.mark.slow
def test_disconnected_models_largest_kept_others_reported_or_written(tmp_path):
    kermit = shared_data("kermit")  # a second real scene (SfM must register it on its own)
    d = tmp_path / "photos"
    d.mkdir()
    for s in TEMPLE6:  # two scenes in one folder: two models
        shutil.copy(EXAMPLE / s, d / s)
    for f in sorted(kermit.glob("*.jpg"))[:6]:
        shutil.copy(f, d / f.name)
    out = tmp_path / "out"
    args = ["sfm", d, out, "--sfm-preset", "fast", "--max-image-size", 640, "--num-threads", 1]
    code, text = run(*args, "--all-models")
    assert code == 0, text
    assert "6 of 12 images registered" in text
    other = out / "other_models" / "1"
    assert "another model (6 images, " in text and f"written to {other}" in text, text
    kept = {v.name[:6] for v in workspace.load_views(out)}
    views = workspace.load_views(other)
    assert len(views) == 6 and {v.name[:6] for v in views} != kept  # the other scene
    code, text = run("depth", other, "--method", "planesweep", "--max-size", 96, "--num-depths", 8)
    assert code == 0 and "depth: 6 views computed" in text, text
    # without the flag: the largest kept, the other reported, and the old copy removed
    code, text = run(*args)
    assert code == 0 and "was not kept (--all-models writes it)" in text, text
    assert not (out / "other_models").exists()
