"""Writing pictures and videos (MP4 through OpenCV, GIF through Pillow), atomically."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

__all__ = ["write_png", "write_video"]


def _tmp_beside(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; the final file gets the usual mode
    return Path(tmp)


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    import cv2

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"picture path must end in .png, got {str(path)!r}")
    tmp = _tmp_beside(path)
    try:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1])):
            raise OSError(f"OpenCV could not write {path}")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB frames to ``path`` (.mp4 or .gif); returns the number of frames written.

    The file appears only when complete: frames go to a temporary file that is renamed at the end.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".mp4", ".gif"):
        raise ValueError(f"video path must end in .mp4 or .gif, got {str(path)!r}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    tmp = _tmp_beside(path)
    n = 0
    try:
        if ext == ".mp4":
            import cv2

            writer = None
            for f in frames:
                if writer is None:
                    h, w = f.shape[:2]
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                    if not writer.isOpened():
                        raise OSError(f"OpenCV cannot open an MP4 writer for {path}")
                writer.write(np.ascontiguousarray(f[..., ::-1]))
                n += 1
            if writer is not None:
                writer.release()
        else:
            from PIL import Image

            images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
            n = len(images)
            if n:
                images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                               duration=int(round(1000 / fps)), loop=0)
        if n == 0:
            raise ValueError("no frames to write")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return n
