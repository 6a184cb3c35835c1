"""Cameras from EXIF (cider_pipeline/io/exif.py; sfm/photos.py camera_groups; colmap_steps
extract_features_by_camera): the tags read from JPEGs written here, the focal length in pixels,
photos grouped into shared cameras, and the priors COLMAP's database receives."""
import struct

import cv2
import numpy as np
import pycolmap
import pytest

from cider_pipeline.io.exif import CameraExif, focal_pixels, read_camera_exif
from cider_pipeline.sfm.colmap_steps import extract_features_by_camera, resolve_conf
from cider_pipeline.sfm.photos import camera_groups


def exif_segment(make=None, model=None, focal=None, focal35=None, plane_res=None, pixel_x=None,
                 orientation=None, order="<"):
    """An APP1 Exif segment (TIFF, byte order ``order``) with the given tags."""
    ifd0, exif = [], []
    if make:
        ifd0.append((0x010F, 2, make.encode() + b"\0"))
    if model:
        ifd0.append((0x0110, 2, model.encode() + b"\0"))
    if orientation:
        ifd0.append((0x0112, 3, orientation))
    if focal:
        exif.append((0x920A, 5, (round(focal * 100), 100)))
    if focal35:
        exif.append((0xA405, 3, focal35))
    if plane_res:  # pixels per mm
        exif += [(0xA20E, 5, (round(plane_res * 1000), 1000)), (0xA210, 3, 4)]
    if pixel_x:
        exif.append((0xA002, 4, pixel_x))
    ifd0.append((0x8769, 4, None))  # the Exif IFD's offset, filled in below

    def ifd(entries, start):
        """bytes of an IFD at ``start`` and its out-of-line data after it."""
        entries = sorted(entries)
        data_at = start + 2 + 12 * len(entries) + 4
        head, data = struct.pack(order + "H", len(entries)), b""
        for tag, typ, value in entries:
            if typ == 2:
                raw, count = value, len(value)
            elif typ == 5:
                raw, count = struct.pack(order + "II", *value), 1
            elif typ == 3:
                raw, count = struct.pack(order + "H", value) + b"\0\0", 1
            else:
                raw, count = struct.pack(order + "I", value), 1
            if len(raw) <= 4:
                head += struct.pack(order + "HHI", tag, typ, count) + raw.ljust(4, b"\0")
            else:
                head += struct.pack(order + "HHII", tag, typ, count, data_at + len(data))
                data += raw
        return head + b"\0\0\0\0" + data

    first = ifd([e for e in ifd0 if e[0] != 0x8769] + [(0x8769, 4, 0)], 8)
    exif_at = 8 + len(first)
    first = ifd([e for e in ifd0 if e[0] != 0x8769] + [(0x8769, 4, exif_at)], 8)
    tiff = (b"II" if order == "<" else b"MM") + struct.pack(order + "HI", 42, 8) + first + ifd(exif, exif_at)
    body = b"Exif\0\0" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body


def write_jpeg(path, w=160, h=120, seed=0, **tags):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 256, (h // 4, w // 4, 3), dtype=np.uint8), (w, h),
                     interpolation=cv2.INTER_NEAREST)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    data = buf.tobytes()
    path.write_bytes(data[:2] + (exif_segment(**tags) if tags else b"") + data[2:])


@pytest.mark.parametrize("order", ["<", ">"])
def test_the_camera_tags_are_read_in_either_byte_order(tmp_path, order):
    write_jpeg(tmp_path / "a.jpg", make="Acme", model="Phone 7", focal=4.25, focal35=26, plane_res=720.0,
               pixel_x=4032, order=order)
    e = read_camera_exif(tmp_path / "a.jpg")
    assert (e.make, e.model, e.focal_mm, e.focal_35mm, e.pixel_x_dimension) == ("Acme", "Phone 7", 4.25, 26, 4032)
    assert e.plane_x_res_per_mm == pytest.approx(720.0)
    assert cv2.imread(str(tmp_path / "a.jpg")).shape == (120, 160, 3)  # still a readable JPEG


def test_photos_without_or_with_damaged_exif_give_no_tags(tmp_path):
    write_jpeg(tmp_path / "plain.jpg")
    assert read_camera_exif(tmp_path / "plain.jpg") == CameraExif()
    data = (tmp_path / "plain.jpg").read_bytes()
    body = b"Exif\0\0II*\0\xff\xff\xff\x7f"  # an IFD offset past the end
    (tmp_path / "bad.jpg").write_bytes(data[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + data[2:])
    assert read_camera_exif(tmp_path / "bad.jpg") == CameraExif()
    cv2.imwrite(str(tmp_path / "p.png"), np.zeros((8, 8, 3), np.uint8))
    assert read_camera_exif(tmp_path / "p.png") == CameraExif()


def test_focal_in_pixels_from_the_sensor_pitch_else_the_35mm_equivalent():
    # 4.25 mm at 720 px/mm on a 4032 x 3024 sensor: 3060 px; at a quarter of the size, 765 px
    e = CameraExif(focal_mm=4.25, focal_35mm=26, plane_x_res_per_mm=720.0, pixel_x_dimension=4032)
    assert focal_pixels(e, (4032, 3024)) == (pytest.approx(3060.0), "exif sensor")
    assert focal_pixels(e, (4032, 3024), (1008, 756)) == (pytest.approx(765.0), "exif sensor")
    # the photo was saved at half its size with the tags unchanged: the pitch scales with it
    assert focal_pixels(e, (2016, 1512))[0] == pytest.approx(1530.0)
    # rotated by EXIF (upright 3024 x 4032): the pitch refers to the stored width, 4032
    r = CameraExif(focal_mm=4.25, plane_x_res_per_mm=720.0, pixel_x_dimension=4032, orientation=6)
    assert focal_pixels(r, (3024, 4032))[0] == pytest.approx(3060.0)
    # 35 mm equivalent over the diagonal (43.27 mm): 26 mm on a 4032 x 3024 image
    f35 = CameraExif(focal_mm=4.25, focal_35mm=26)
    assert focal_pixels(f35, (4032, 3024)) == (pytest.approx(26 * 5040 / 43.2666, rel=1e-4), "exif 35mm")
    assert focal_pixels(CameraExif(focal_mm=4.25), (4032, 3024)) == (None, "none")  # no sensor size
    assert focal_pixels(CameraExif(focal_35mm=1), (4032, 3024)) == (None, "none")  # implausible: 0.03 x


def test_photos_are_grouped_by_size_and_exif_camera(tmp_path):
    tags_a = {"make": "Acme", "model": "A", "focal": 4.0, "focal35": 28}
    for i in range(3):
        write_jpeg(tmp_path / f"a{i}.jpg", seed=i, **tags_a)
    write_jpeg(tmp_path / "b0.jpg", seed=5, make="Acme", model="B", focal=6.0, focal35=50)
    write_jpeg(tmp_path / "c0.jpg", seed=6)  # no EXIF
    write_jpeg(tmp_path / "c1.jpg", seed=7)  # no EXIF
    write_jpeg(tmp_path / "d0.jpg", w=120, h=160, seed=8, **tags_a)  # same camera, other size
    names = sorted(p.name for p in tmp_path.iterdir())
    groups = {tuple(g.names): g for g in camera_groups(tmp_path, tmp_path, names, "exif")}
    assert set(groups) == {("a0.jpg", "a1.jpg", "a2.jpg"), ("b0.jpg",), ("c0.jpg",), ("c1.jpg",), ("d0.jpg",)}
    a = groups[("a0.jpg", "a1.jpg", "a2.jpg")]
    assert a.focal == pytest.approx(28 * 200 / 43.2666, rel=1e-4) and a.focal_from == "exif 35mm"
    assert groups[("c0.jpg",)].focal is None and groups[("c0.jpg",)].focal_from == "none"
    agree = {tuple(g.names) for g in camera_groups(tmp_path, tmp_path, names, "agree")}
    assert ("c0.jpg", "c1.jpg") in agree and ("a0.jpg", "a1.jpg", "a2.jpg") in agree  # no EXIF: by size
    single = camera_groups(tmp_path, tmp_path, ["a0.jpg", "a1.jpg", "b0.jpg"], "single")
    assert len(single) == 1 and single[0].focal is not None  # all three have a prior: their median


def test_colmap_gets_one_camera_per_group_with_the_exif_prior(tmp_path):
    for i in range(3):
        write_jpeg(tmp_path / f"a{i}.jpg", seed=i, make="Acme", model="A", focal=4.0, focal35=28)
    write_jpeg(tmp_path / "c0.jpg", seed=9)
    names = ["a0.jpg", "a1.jpg", "a2.jpg", "c0.jpg"]
    groups = camera_groups(tmp_path, tmp_path, names, "exif")
    cfg = resolve_conf("fast")["features"]
    extract_features_by_camera(tmp_path / "db.db", tmp_path, groups, cfg, "SIMPLE_RADIAL", 1)
    db = pycolmap.Database.open(str(tmp_path / "db.db"))
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        by_name = {im.name: cams[im.camera_id] for im in db.read_all_images()}
    finally:
        db.close()
    assert len(cams) == 2 and len(by_name) == 4
    a = by_name["a0.jpg"]
    assert by_name["a1.jpg"].camera_id == by_name["a2.jpg"].camera_id == a.camera_id
    assert a.has_prior_focal_length and a.focal_length == pytest.approx(28 * 200 / 43.2666, rel=1e-3)
    c = by_name["c0.jpg"]
    assert c.camera_id != a.camera_id and c.focal_length == pytest.approx(1.2 * 160)  # COLMAP's default
