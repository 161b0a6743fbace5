"""Reading and writing frames with OpenCV, with errors that name the file.

OpenCV decodes to **BGR**; our models take **RGB**. These helpers return RGB by default
(``color='bgr'`` keeps OpenCV's order, e.g. to hand frames to ``Predictor.predict(color='bgr')``
without a copy) and take RGB when writing. ``cv2.imread`` and ``VideoCapture`` fail silently
(``None`` / ``False``); here that becomes :class:`MediaError`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv")
COLORS = ("rgb", "bgr")


class MediaError(ValueError):
    """An image or video that cannot be read or written; the message names the file."""


def is_image(path: str | Path) -> bool:
    return Path(path).suffix.lower() in IMAGE_SUFFIXES


def is_video(path: str | Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def _check_color(color: str) -> None:
    if color not in COLORS:
        raise ValueError(f"color must be one of {COLORS}, got '{color}'")


def read_image(path: str | Path, color: str = "rgb") -> np.ndarray:
    """An H×W×3 uint8 image (grey and alpha images become 3-channel)."""
    _check_color(color)
    path = Path(path)
    if not path.is_file():
        raise MediaError(f"image not found: {path}")
    data = np.fromfile(str(path), np.uint8)  # imdecode, unlike imread, tells empty from corrupt
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise MediaError(f"cannot decode image {path} (corrupt or not an image)")
    return image[..., ::-1].copy() if color == "rgb" else image


def write_image(path: str | Path, image: np.ndarray, color: str = "rgb") -> Path:
    """Write an H×W×3 (or H×W) uint8 image; the format follows the suffix."""
    _check_color(color)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.asarray(image, np.uint8)
    if image.ndim == 3 and color == "rgb":
        image = image[..., ::-1]
    ok, buf = cv2.imencode(path.suffix or ".png", np.ascontiguousarray(image))
    if not ok:
        raise MediaError(f"cannot encode image {path}")
    buf.tofile(str(path))
    return path


@dataclasses.dataclass(frozen=True)
class VideoInfo:
    fps: float
    frame_count: int  # as the container reports it (may be approximate for some codecs)
    height: int
    width: int


def _open(path: str | Path) -> cv2.VideoCapture:
    path = Path(path)
    if not path.is_file():
        raise MediaError(f"video not found: {path}")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise MediaError(f"cannot open video {path} (corrupt or unsupported codec)")
    return cap


def video_info(path: str | Path) -> VideoInfo:
    cap = _open(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or 0.0
        return VideoInfo(fps=fps if fps > 0 else 25.0,
                         frame_count=int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
                         height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                         width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
    finally:
        cap.release()


def iter_frames(path: str | Path, color: str = "rgb") -> Iterator[np.ndarray]:
    """Yield the frames of a video as H×W×3 uint8; a video without a single frame is an error."""
    _check_color(color)
    cap = _open(path)
    count = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            count += 1
            yield frame[..., ::-1].copy() if color == "rgb" else frame
    finally:
        cap.release()
    if count == 0:
        raise MediaError(f"video {path} has no readable frame")


def read_video(path: str | Path, color: str = "rgb") -> np.ndarray:
    """All frames as one N×H×W×3 uint8 array (short clips and tests)."""
    return np.stack(list(iter_frames(path, color)))


class VideoWriter:
    """``with VideoWriter(path, fps) as w: w.write(frame)``; the size is taken from the first
    frame. MPEG-4 Part 2 (``mp4v``), which every OpenCV build can encode."""

    def __init__(self, path: str | Path, fps: float, fourcc: str = "mp4v",
                 color: str = "rgb") -> None:
        _check_color(color)
        self.path = Path(path)
        self.fps = float(fps)
        self.fourcc = fourcc
        self.color = color
        self.frames = 0
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None

    def write(self, frame: np.ndarray) -> None:
        frame = np.asarray(frame, np.uint8)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise MediaError(f"{self.path}: frames must be H×W×3, got {frame.shape}")
        h, w = frame.shape[:2]
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*self.fourcc),
                                           self.fps, (w, h))
            if not self._writer.isOpened():
                raise MediaError(f"cannot open {self.path} for writing ({self.fourcc})")
            self._size = (h, w)
        elif (h, w) != self._size:
            raise MediaError(f"{self.path}: frame {self.frames} is {h}×{w}, "
                             f"the video is {self._size[0]}×{self._size[1]}")
        self._writer.write(np.ascontiguousarray(frame[..., ::-1] if self.color == "rgb"
                                                else frame))
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def write_video(path: str | Path, frames: np.ndarray | list[np.ndarray], fps: float = 10.0,
                color: str = "rgb") -> Path:
    with VideoWriter(path, fps, color=color) as writer:
        for frame in frames:
            writer.write(frame)
    return Path(path)
