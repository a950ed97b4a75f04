"""Video files: RGB frames to mp4 (OpenCV), for the run directory and
`novaplan imagine`."""

from pathlib import Path

import cv2
import numpy as np


def write_mp4(path: Path, frames: np.ndarray, fps: float):
    """Writes RGB frames as an mp4 (OpenCV's mp4v codec)."""
    height, width = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"),
                             fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"cannot open a video writer for {path}")
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
