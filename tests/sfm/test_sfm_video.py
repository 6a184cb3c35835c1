"""Video input (cider_pipeline/sfm/video.py): frames chosen by camera motion and sharpness from
clips made here from the example photos, --frames, the record, and the one-line errors."""
import json
import shutil

import cv2
import pytest

from conftest import EXAMPLE, one_line_error, run
from cider_pipeline import sfm
from cider_pipeline.sfm import video
from cider_pipeline.utils import CiderError


def write_clip(path, frames, fps=10.0):
    """An MJPEG .avi of the BGR ``frames`` (opencv's pip builds always have this codec)."""
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert out.isOpened()
    for f in frames:
        out.write(f)
    out.release()
    return path


def temple(i, scale=0.5):
    img = cv2.imread(str(EXAMPLE / f"templeSR{i:04d}.png"))
    return cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def test_each_view_is_taken_once_and_still_frames_are_skipped(tmp_path):
    # six views, each held for four frames (a camera that stops at each place)
    clip = write_clip(tmp_path / "clip.avi", [temple(i) for i in range(6, 12) for _ in range(4)])
    frames_dir, rec = video.extract_frames(clip, tmp_path / "ws", progress=False)
    assert frames_dir == tmp_path / "ws" / "sfm" / "frames"
    assert rec["frames_read"] == 24 and rec["fps"] == pytest.approx(10.0)
    held = [f["index"] // 4 for f in rec["frames"]]
    assert held == sorted(set(held)) == list(range(6))  # one frame of each view, in time order
    for f in rec["frames"]:
        assert f["time"] == pytest.approx(f["index"] / 10.0)
        assert (frames_dir / f["name"]).is_file()
    names = [f["name"] for f in rec["frames"]]
    assert names == sorted(names)
    on_disk = json.loads((frames_dir / "frames.json").read_text())
    assert on_disk["frames"] == rec["frames"]
    # a rerun with the same clip and settings reuses the frames
    mtime = (frames_dir / names[0]).stat().st_mtime_ns
    _, again = video.extract_frames(clip, tmp_path / "ws", progress=False)
    assert again["frames"] == rec["frames"] and (frames_dir / names[0]).stat().st_mtime_ns == mtime


def test_frames_bounds_the_count_and_blurred_frames_are_not_chosen(tmp_path):
    frames = []
    for i in range(6, 12):
        sharp = temple(i)
        frames += [cv2.GaussianBlur(sharp, (0, 0), 4), sharp, cv2.GaussianBlur(sharp, (0, 0), 4)]
    clip = write_clip(tmp_path / "clip.avi", frames)
    _, rec = video.extract_frames(clip, tmp_path / "ws", max_frames=3, progress=False)
    assert len(rec["frames"]) == 3
    _, rec = video.extract_frames(clip, tmp_path / "ws2", progress=False)
    assert all(f["index"] % 3 == 1 for f in rec["frames"])  # the sharp frame of each view
    assert len(rec["frames"]) == 6


def test_undecodable_still_and_blurred_clips_are_one_line_errors(tmp_path):
    (tmp_path / "bad.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video")
    with pytest.raises(CiderError, match=r"bad.mp4: (cannot open the video|no frame could be decoded)"):
        sfm.main(tmp_path / "bad.mp4", tmp_path / "ws", progress=False)
    still = write_clip(tmp_path / "still.avi", [temple(6)] * 12)
    with pytest.raises(CiderError, match=r"still.avi: the camera hardly moves"):
        sfm.main(still, tmp_path / "ws", progress=False)
    assert not (tmp_path / "ws" / "sfm" / "frames").exists()  # nothing half-written
    with pytest.raises(CiderError, match=r"--frames is for a video"):
        sfm.main(EXAMPLE, tmp_path / "ws", frames=10)
    with pytest.raises(CiderError, match=r"--frames 2: need at least 3"):
        video.extract_frames(still, tmp_path / "ws", max_frames=2)


def test_a_clip_that_moves_only_while_blurred_is_an_error(tmp_path):
    # a still, sharp start, then a fast pan whose frames are all motion-blurred
    frames = [temple(6)] * 20 + [cv2.GaussianBlur(temple(i), (0, 0), 5) for i in range(6, 12)]
    clip = write_clip(tmp_path / "blur.avi", frames)
    with pytest.raises(CiderError, match=r"blur.avi: only 1 sharp frame\(s\) among \d+ chosen; the clip is too blurred"):
        video.extract_frames(clip, tmp_path / "ws", progress=False)
    assert not (tmp_path / "ws" / "sfm" / "frames").exists()


def test_the_cli_takes_a_video_and_says_what_is_wrong_in_one_line(tmp_path):
    (tmp_path / "bad.mov").write_bytes(b"garbage")
    code, out = run("sfm", tmp_path / "bad.mov", tmp_path / "ws")
    assert code != 0 and "bad.mov" in one_line_error(out)
    still = write_clip(tmp_path / "still.avi", [temple(6)] * 8)
    code, out = run("reconstruct", still, tmp_path / "ws", "--frames", "5")
    assert code != 0 and "hardly moves" in one_line_error(out)
    code, out = run("sfm", "--help")
    assert "--frames" in out and "video" in out


@pytest.mark.slow
def test_a_clip_of_the_photos_registers_like_the_photos(tmp_path):
    names = [f"templeSR{i:04d}.png" for i in range(6, 12)]
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in names:
        shutil.copy(EXAMPLE / n, photos / n)
    s_photos = sfm.main(photos, tmp_path / "ws_photos", "fast", num_threads=2, progress=False)
    clip = write_clip(tmp_path / "clip.avi", [cv2.imread(str(photos / n)) for n in names for _ in range(3)])
    s_clip = sfm.main(clip, tmp_path / "ws_clip", "fast", num_threads=2, progress=False)
    assert len(s_clip["video"]["frames"]) == 6 and s_clip["images"] == 6
    assert s_clip["registered"] == s_photos["registered"]
    assert s_clip["image_dir"] == str(tmp_path / "ws_clip" / "sfm" / "frames")
