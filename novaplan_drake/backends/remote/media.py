"""Encodings of images, videos and arrays on the services' wire.

NovaPlan's services move media as base64 text inside JSON (or raw bytes on
result endpoints): videos as MP4 files, images as JPEG or PNG files, arrays
as `np.save` bytes, which are always loaded with `allow_pickle=False` so a
reply can never execute code (novaplan-interop.md sections 3.4, 4.2, 5.2).

OpenCV reads and writes video only through files, so the MP4 helpers go
through a temporary directory. Arrays in this project are RGB; OpenCV's
are BGR, and the conversion happens here and nowhere else.
"""

import base64
import io
import os
import tempfile

import cv2
import numpy as np


def to_base64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def from_base64(text: str) -> bytes:
    """Decodes base64 text; raises ValueError on malformed input."""
    return base64.b64decode(text.encode("ascii"), validate=True)


def _require_rgb_image(image: np.ndarray, name: str) -> None:
    if not (isinstance(image, np.ndarray) and image.ndim == 3
            and image.shape[2] == 3 and image.dtype == np.uint8):
        raise ValueError(
            f"{name} must be an H x W x 3 uint8 RGB image, got "
            f"{getattr(image, 'shape', None)} "
            f"{getattr(image, 'dtype', type(image).__name__)}")


def video_frames(frames):
    """The frames of a GeneratedVideo, or `frames` unchanged."""
    return getattr(frames, "frames", frames)


def require_rgb_video(frames: np.ndarray, name: str = "frames") -> None:
    """Raises ValueError naming `name` unless frames is T x H x W x 3
    uint8 with T >= 1."""
    if not (isinstance(frames, np.ndarray) and frames.ndim == 4
            and frames.shape[0] >= 1 and frames.shape[3] == 3
            and frames.dtype == np.uint8):
        raise ValueError(
            f"{name} must be a T x H x W x 3 uint8 RGB video, got "
            f"{getattr(frames, 'shape', None)} "
            f"{getattr(frames, 'dtype', type(frames).__name__)}")


def encode_jpeg(image_rgb: np.ndarray, quality: int = 95) -> bytes:
    _require_rgb_image(image_rgb, "image")
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV could not encode the image as JPEG")
    return buffer.tobytes()


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB uint8 image or a single-channel uint8/uint16
    image (the latter stored as is, e.g. millimetre depth)."""
    if image.ndim == 3:
        _require_rgb_image(image, "image")
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif not (image.ndim == 2 and image.dtype in (np.uint8, np.uint16)):
        raise ValueError(f"encode_png: expected RGB uint8 or a uint8/uint16 "
                         f"single-channel image, got {image.shape} "
                         f"{image.dtype}")
    ok, buffer = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return buffer.tobytes()


def decode_image_rgb(data: bytes) -> np.ndarray:
    """An H x W x 3 uint8 RGB image from PNG/JPEG bytes; ValueError if the
    bytes are not an image."""
    array = np.frombuffer(data, dtype=np.uint8)
    image = cv2.imdecode(array, cv2.IMREAD_COLOR) if array.size else None
    if image is None:
        raise ValueError(f"{len(data)} bytes that are not a PNG/JPEG image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def encode_depth_png(depth_m: np.ndarray, metres_per_unit: float) -> bytes:
    """A 16-bit PNG of depth in units of `metres_per_unit` (0.001 = mm).

    Holes (NaN, inf, <= 0) become 0, the sensors' "no return", and values
    beyond 65535 units are clipped (65.535 m at 1 mm), as NovaPlan stages
    its own depth (novaplan-interop.md section 1.3).
    """
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be H x W, got {depth_m.shape}")
    if not metres_per_unit > 0:
        raise ValueError(f"metres_per_unit must be positive, got "
                         f"{metres_per_unit}")
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    units = np.zeros(depth.shape, dtype=np.float64)
    units[valid] = np.round(depth[valid] / metres_per_unit)
    return encode_png(np.clip(units, 0, 65535).astype(np.uint16))


def encode_mp4(frames_rgb: np.ndarray, fps: float) -> bytes:
    """MP4 (MPEG-4 part 2, 'mp4v') bytes of a T x H x W x 3 RGB video.

    mp4v is the codec OpenCV's bundled FFmpeg always has; the services read
    MP4 through FFmpeg, which decodes it.
    """
    require_rgb_video(frames_rgb)
    height, width = frames_rgb.shape[1:3]
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "video.mp4")
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"),
                                 float(fps), (width, height))
        if not writer.isOpened():
            raise ValueError(f"OpenCV cannot write a {width}x{height} MP4")
        try:
            for frame in frames_rgb:
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        with open(path, "rb") as f:
            return f.read()


def decode_mp4(data: bytes) -> tuple[np.ndarray, float]:
    """The frames (T x H x W x 3 uint8 RGB) and container fps of MP4 bytes;
    ValueError if OpenCV decodes no frame."""
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "video.mp4")
        with open(path, "wb") as f:
            f.write(data)
        capture = cv2.VideoCapture(path)
        try:
            fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
            frames = []
            while True:
                ok, frame = capture.read()
                if not ok:
                    break
                frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        finally:
            capture.release()
    if not frames:
        raise ValueError(f"{len(data)} bytes that OpenCV cannot decode as "
                         f"an MP4 video")
    return np.stack(frames), fps


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def load_npy(data: bytes) -> np.ndarray:
    """An array from `np.save` bytes, refusing pickled objects; ValueError
    if the bytes are not a .npy file."""
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{len(data)} bytes that are not a .npy array "
                         f"({e})") from None
