"""A video as SfM's photos: frames chosen by camera motion and sharpness, written as images.

:func:`extract_frames` is the step: it decodes the clip once with opencv to measure each
frame (:func:`measure_frames`: the median optical flow between consecutive frames on small
grey copies, and the sharpness, the variance of the Laplacian), picks the frames
(:func:`choose_frames`: the clip cut into stretches of equal camera motion, the sharpest frame
of each; blurred picks dropped), decodes it again to write them as ``OUT/sfm/frames/NAME.jpg``
(names in time order, so sequential matching pairs neighbours in time) with
``frames.json``: the video's fingerprint, the settings, and each frame's index and timestamp.
A rerun with the same clip and settings reuses the frames.  The folder is written in a staging
folder and swapped in whole.
"""
from __future__ import annotations

import logging
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..utils import CiderError, file_fingerprint, read_json, write_json
from ..workspace import SFM
from .photos import MIN_REGISTERED
from .workspace_writer import replace_outputs

logger = logging.getLogger("cider")

VIDEO_EXTENSIONS = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv"}
FRAMES = "frames"  # OUT/sfm/frames
FRAMES_RECORD = "frames.json"

MEASURE_WIDTH = 160  # frames are measured on grey copies this wide
TEXTURE_GRADIENT = 40.0  # motion is measured where the Sobel gradient of the grey copy exceeds this
#: Camera motion (median optical flow, as a share of the frame width) between two chosen frames
#: when ``--frames`` is not given
MOTION_STEP = 0.015
MAX_FRAMES = 300  # at most this many frames without --frames
#: A chosen frame whose sharpness is below this share of the clip's median, or of a frame a
#: quarter of a second away, is dropped as blurred
MIN_SHARPNESS = 0.3
#: Less camera motion than this (share of the width, over the whole clip) is no motion
MIN_TOTAL_MOTION = 0.02


def is_video(path) -> bool:
    return Path(path).is_file() and Path(path).suffix.lower() in VIDEO_EXTENSIONS


@dataclass
class FrameStats:
    index: np.ndarray  # frame numbers
    time: np.ndarray  # seconds from the start
    motion: np.ndarray  # median optical flow from the previous frame, share of the width (0 for the first)
    sharpness: np.ndarray  # variance of the Laplacian of the grey frame
    fps: float
    size: tuple[int, int]


def extract_frames(video, out, *, max_frames: int | None = None, progress: bool = True) -> tuple[Path, dict]:
    """The frames of ``video`` for SfM in ``OUT/sfm/frames`` (see the module docstring), and
    what the summary records of them (``video``, ``fps``, ``frames_read``, ``frames``: name,
    index, time in seconds, sharpness).  ``max_frames`` (``--frames``): this many frames,
    spread evenly over the camera's motion (default: one per :data:`MOTION_STEP` of motion, at
    most :data:`MAX_FRAMES`).  One-line errors for a clip that cannot be decoded, one without
    camera motion, or one whose frames are all too blurred."""
    video, out = Path(video), Path(out)
    if max_frames is not None and max_frames < MIN_REGISTERED:
        raise CiderError(f"--frames {max_frames}: need at least {MIN_REGISTERED} frames for SfM")
    settings = {"max_frames": max_frames, "motion_step": MOTION_STEP, "max_frames_default": MAX_FRAMES,
                "min_sharpness": MIN_SHARPNESS, "measure_width": MEASURE_WIDTH}
    frames_dir = out / SFM / FRAMES
    fingerprint = file_fingerprint(video)
    done = _recorded(frames_dir, fingerprint, settings)
    if done is not None:
        logger.info("sfm: the frames of %s are up to date in %s", video, frames_dir)
        return frames_dir, done
    stats = measure_frames(video, progress)
    chosen = choose_frames(stats, max_frames, video)
    (out / SFM).mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".run-frames-", dir=out / SFM))
    try:
        names = _write_frames(video, stats, chosen, staging / FRAMES)
        record = {"video": str(video), "fps": stats.fps, "frames_read": int(len(stats.index)),
                  "size": list(stats.size),
                  "frames": [{"name": n, "index": int(stats.index[k]), "time": round(float(stats.time[k]), 4),
                              "sharpness": round(float(stats.sharpness[k]), 2)} for n, k in zip(names, chosen)]}
        write_json(staging / FRAMES / FRAMES_RECORD, {"fingerprint": fingerprint, "settings": settings, **record})
        replace_outputs(staging, out / SFM, [FRAMES])
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    logger.info("sfm: %d frames of %d chosen from %s (%.1f fps) -> %s", len(chosen), len(stats.index), video,
                stats.fps, frames_dir)
    return frames_dir, record


def measure_frames(video: Path, progress: bool = True) -> FrameStats:
    """Decode ``video`` once: each frame's time, motion from the previous frame and sharpness."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise CiderError(f"{video}: cannot open the video (not a video opencv can decode, or damaged)")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    fps = fps if 0 < fps < 1000 else 30.0
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    index, times, motion, sharp = [], [], [], []
    prev = None
    size = None
    bar = tqdm(total=count or None, desc="video frames", unit="frame", disable=not progress, leave=False)
    try:
        k = 0
        while True:
            ok, frame = cap.read()
            if not ok or frame is None:
                break
            grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            size = (grey.shape[1], grey.shape[0])
            small = cv2.resize(grey, (MEASURE_WIDTH, max(1, round(MEASURE_WIDTH * grey.shape[0] / grey.shape[1]))),
                               interpolation=cv2.INTER_AREA)
            if prev is None:
                m = 0.0
            else:
                m = _motion(prev, small)
            index.append(k)
            times.append(k / fps)
            motion.append(m)
            sharp.append(float(cv2.Laplacian(_measure_size(grey), cv2.CV_32F).var()))
            prev = small
            k += 1
            bar.update(1)
    finally:
        bar.close()
        cap.release()
    if not index:
        raise CiderError(f"{video}: no frame could be decoded (damaged, or a codec opencv lacks)")
    return FrameStats(np.array(index), np.array(times), np.array(motion), np.array(sharp), float(fps), size)


def _motion(prev: np.ndarray, cur: np.ndarray) -> float:
    """Camera motion between two small grey frames, a share of their width: the median optical
    flow (Farneback) over the textured pixels of ``prev`` (flat ones, a plain background, say
    nothing about motion), or the mean grey change where nothing is textured."""
    if np.array_equal(prev, cur):
        return 0.0
    flow = cv2.calcOpticalFlowFarneback(prev, cur, None, 0.5, 3, 15, 3, 5, 1.2, 0)
    magnitude = np.hypot(flow[..., 0], flow[..., 1])
    gx, gy = cv2.Sobel(prev, cv2.CV_32F, 1, 0), cv2.Sobel(prev, cv2.CV_32F, 0, 1)
    textured = np.hypot(gx, gy) > TEXTURE_GRADIENT
    if textured.sum() < 0.01 * prev.size:
        return float(np.abs(prev.astype(np.float32) - cur).mean()) / 255.0
    return float(np.median(magnitude[textured])) / prev.shape[1]


def _measure_size(grey: np.ndarray) -> np.ndarray:
    """The grey frame at most 640 pixels wide: sharpness is compared at one scale."""
    if grey.shape[1] <= 640:
        return grey
    return cv2.resize(grey, (640, round(640 * grey.shape[0] / grey.shape[1])), interpolation=cv2.INTER_AREA)


def choose_frames(stats: FrameStats, max_frames: int | None, video: Path) -> list[int]:
    """Positions (into ``stats``) of the frames for SfM: the clip cut into stretches of equal
    camera motion (``max_frames`` of them, else one per :data:`MOTION_STEP`, at most
    :data:`MAX_FRAMES`), the sharpest frame of each, then those dropped with a warning whose
    sharpness is below :data:`MIN_SHARPNESS` of the clip's median or of a sharper frame a
    quarter of a second away (a stretch of a blurred moment)."""
    travel = np.cumsum(stats.motion)
    total = float(travel[-1])
    if total < MIN_TOTAL_MOTION or len(stats.index) < MIN_REGISTERED:
        raise CiderError(f"{video}: the camera hardly moves in this clip ({len(stats.index)} frames, motion "
                         f"{100 * total:.1f} % of the frame width in all); SfM needs views from different places")
    n = max_frames or min(MAX_FRAMES, max(MIN_REGISTERED, int(total / MOTION_STEP) + 1))
    n = min(n, len(stats.index))
    edges = np.linspace(0.0, total, n + 1)
    stretch = np.clip(np.searchsorted(edges, travel, side="right") - 1, 0, n - 1)
    chosen = []
    for s in range(n):
        members = np.flatnonzero(stretch == s)
        if members.size:
            chosen.append(int(members[np.argmax(stats.sharpness[members])]))
    median = float(np.median(stats.sharpness))
    window = max(2, round(stats.fps / 4))  # frames either side: a quarter of a second

    def blurred(k: int) -> bool:
        near = stats.sharpness[max(0, k - window):k + window + 1]
        return stats.sharpness[k] < MIN_SHARPNESS * max(median, float(near.max()))

    sharp = [k for k in chosen if not blurred(k)]
    if len(sharp) < len(chosen):
        logger.warning("sfm: %d of %d chosen frames of %s are too blurred (sharpness under %d %% of the "
                       "clip's median or of a frame within %d frames) and were left out",
                       len(chosen) - len(sharp), len(chosen), video, round(100 * MIN_SHARPNESS), window)
    if len(sharp) < MIN_REGISTERED:
        raise CiderError(f"{video}: only {len(sharp)} sharp frame(s) among {len(chosen)} chosen; the clip is too "
                         "blurred or too short for SfM")
    return sharp


def _write_frames(video: Path, stats: FrameStats, chosen: list[int], dest: Path) -> list[str]:
    """Decode ``video`` again and write the ``chosen`` frames as JPEGs (quality 95) into ``dest``."""
    dest.mkdir(parents=True)
    wanted = {int(stats.index[k]): k for k in chosen}
    digits = max(6, len(str(int(stats.index[-1]))))
    names = {}
    cap = cv2.VideoCapture(str(video))
    try:
        k = 0
        while wanted.keys() - names.keys():
            ok, frame = cap.read()
            if not ok or frame is None:
                break
            if k in wanted:
                name = f"frame_{k:0{digits}d}.jpg"
                if not cv2.imwrite(str(dest / name), frame, [cv2.IMWRITE_JPEG_QUALITY, 95]):
                    raise CiderError(f"{dest / name}: cannot write the frame")
                names[k] = name
            k += 1
    finally:
        cap.release()
    missing = wanted.keys() - names.keys()
    if missing:
        raise CiderError(f"{video}: frame {min(missing)} could not be decoded a second time (damaged clip?)")
    return [names[int(stats.index[k])] for k in chosen]


def _recorded(frames_dir: Path, fingerprint: str, settings: dict) -> dict | None:
    """The record of frames already extracted from the same clip with the same settings, or None."""
    try:
        rec = read_json(frames_dir / FRAMES_RECORD)
    except (OSError, ValueError):
        return None
    if rec.get("fingerprint") != fingerprint or rec.get("settings") != settings:
        return None
    if not all((frames_dir / f["name"]).is_file() for f in rec.get("frames", [])):
        return None
    return {k: v for k, v in rec.items() if k not in ("fingerprint", "settings")}
