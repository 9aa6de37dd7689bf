"""NWM's image transform with OpenCV: centre-crop to 4:3, resize to the model size, [-1, 1].

NWM (misc.py) does CenterCropAR → torchvision Resize((224, 224)) on a PIL image → ToTensor →
Normalize(0.5, 0.5). Here:
- the crop box is torchvision's center_crop box (offsets int(round((in − out) / 2)));
  NWM keeps the full height of any landscape image, which for one narrower than 4:3 asks
  torchvision for a crop wider than the image and zero-pads the sides; this module crops the height
  instead (the largest 4:3 box inside), so no black bars reach the model. 4:3 sources (NWM's
  320×240 and 640×480 frames) are not cropped at all, so this never differs there;
- resizing uses cv2.INTER_AREA when shrinking (both axes) and cv2.INTER_LINEAR otherwise.
  PIL's bilinear resize (what torchvision calls on PIL images) is antialiased: when shrinking it
  averages a triangle window as wide as the scale; INTER_AREA averages a box of the same width,
  the closest OpenCV filter (INTER_LINEAR would alias). experiments/bench_data.py prints the
  mean absolute difference to a PIL-style filter;
- [-1, 1] is a lookup table of torchvision's exact float32 values ((x / 255 − 0.5) / 0.5),
  applied after OpenCV's BGR is turned into RGB;
- `reduced_decode=True` (opt-in, off by default) lets libjpeg decode at half size when that
  still covers the model size: about twice as fast, pixels slightly different (bench_data.py).
Images are NHWC float32, RGB. The way back is `to_uint8` (the one float → uint8 rule of the
project: clip to [−1, 1], scale to [0, 255], round half up) and `encode_image` (PNG / JPEG bytes).
"""

from __future__ import annotations

import cv2
import numpy as np

from mwmjax.errors import MWMError

IMAGE_ASPECT_RATIO = 4 / 3  # NWM centre-crops every frame to 4:3 before resizing

# torchvision ToTensor + Normalize(0.5, 0.5) in float32, indexed by the uint8 value.
_TO_UNIT = ((np.arange(256, dtype=np.float32) / np.float32(255.0)) - np.float32(0.5)) / np.float32(0.5)


def _size_hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, (int, np.integer)):
        return int(image_size), int(image_size)
    h, w = image_size
    return int(h), int(w)


def center_crop_box(height: int, width: int, aspect: float = IMAGE_ASPECT_RATIO) -> tuple[int, int, int, int]:
    """(top, left, crop_height, crop_width) of the centred `aspect` (width/height) box."""
    if width > height:
        ch, cw = height, int(height * aspect)
        if cw > width:  # landscape but narrower than `aspect`: keep the width instead (see module doc)
            ch, cw = int(width / aspect), width
    else:
        ch, cw = int(width / aspect), width
    # torchvision center_crop's offsets (Python round, ties to even)
    return int(round((height - ch) / 2.0)), int(round((width - cw) / 2.0)), ch, cw


def center_crop(img: np.ndarray, aspect: float = IMAGE_ASPECT_RATIO) -> np.ndarray:
    """img: (H, W, C) → a (h, w, C) view cropped to `aspect`."""
    top, left, ch, cw = center_crop_box(img.shape[0], img.shape[1], aspect)
    return img[top : top + ch, left : left + cw]


def resize(img: np.ndarray, image_size) -> np.ndarray:
    """img: (h, w, C) uint8 → (H, W, C): INTER_AREA when shrinking, INTER_LINEAR otherwise."""
    out_h, out_w = _size_hw(image_size)
    h, w = img.shape[:2]
    if (h, w) == (out_h, out_w):
        return img
    interp = cv2.INTER_AREA if (out_h <= h and out_w <= w) else cv2.INTER_LINEAR
    return cv2.resize(img, (out_w, out_h), interpolation=interp)


def to_unit_range(img: np.ndarray) -> np.ndarray:
    """uint8 0..255 → float32 [-1, 1] (torchvision's exact values)."""
    return _TO_UNIT[img]


def to_uint8(img) -> np.ndarray:
    """(..., 3) float in [−1, 1] → uint8: clip, (x + 1) · 127.5, round half up. It inverts
    `to_unit_range` exactly (to_uint8(to_unit_range(u)) == u for every uint8 u)."""
    x = (np.clip(np.asarray(img, np.float32), -1.0, 1.0) + 1.0) * 127.5
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def from_uint8(img) -> np.ndarray:
    """uint8 → float32 in [−1, 1] (`to_unit_range` of any integer array)."""
    return to_unit_range(np.asarray(img, np.uint8))


def encode_image(rgb: np.ndarray, ext: str = ".png", quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB → the bytes of a PNG or JPEG file (`quality` for JPEG)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(np.asarray(rgb)[..., ::-1]), params)
    if not ok:
        raise MWMError(f"OpenCV could not encode an image as {ext}; check the opencv-python-headless install")
    return buf.tobytes()


def preprocess_bgr(img_bgr: np.ndarray, image_size=224) -> np.ndarray:
    """img_bgr: (H0, W0, 3) uint8 BGR (OpenCV's order) → (H, W, 3) float32 RGB in [-1, 1]."""
    small = np.ascontiguousarray(resize(center_crop(img_bgr), image_size))
    return cv2.LUT(cv2.cvtColor(small, cv2.COLOR_BGR2RGB), _TO_UNIT)  # one C pass of the 256-entry table over the bytes


def preprocess(img_rgb: np.ndarray, image_size=224) -> np.ndarray:
    """img_rgb: (H0, W0, 3) uint8 RGB → (H, W, 3) float32 RGB in [-1, 1]."""
    return preprocess_bgr(np.ascontiguousarray(img_rgb[..., ::-1]), image_size)


def _truncated_jpeg(buf: np.ndarray) -> bool:
    """A JPEG (starts FF D8) with no end-of-image marker FF D9 in its last KiB: a partial
    write. cv2.imdecode decodes those with a grey lower part instead of failing."""
    if buf.size < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        return False
    tail = buf[-1024:].tobytes()
    return b"\xff\xd9" not in tail


_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_bgr(data, reduce: int = 1) -> np.ndarray | None:
    """Encoded image bytes (JPEG, PNG, ...) → (H, W, 3) uint8 BGR, or None if undecodable or a
    truncated JPEG. reduce 2, 4 or 8 decodes a JPEG straight at 1/reduce size (libjpeg's DCT
    scaling: much faster, slightly different pixels)."""
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    if buf.size == 0 or _truncated_jpeg(buf):
        return None
    img = cv2.imdecode(buf, _REDUCED[reduce])
    return img if img is not None and img.ndim == 3 and img.shape[2] == 3 else None


def load_frame(path, image_size=224, reduced_decode: bool = False) -> np.ndarray | None:
    """An image file → (H, W, 3) float32 RGB in [-1, 1], or None if it cannot be decoded.
    A missing file raises OSError (the caller names it). reduced_decode (opt-in, changes pixels
    slightly): decode at half size when the crop still covers image_size, else at full size."""
    buf = np.fromfile(str(path), dtype=np.uint8)
    img = decode_bgr(buf, 2 if reduced_decode else 1)
    if img is not None and reduced_decode:
        _, _, ch, cw = center_crop_box(*img.shape[:2])
        out_h, out_w = _size_hw(image_size)
        if ch < out_h or cw < out_w:  # too small at half size: decode in full
            img = decode_bgr(buf, 1)
    return None if img is None else preprocess_bgr(img, image_size)
