"""Image files: RGB in the API, OpenCV's BGR only in here."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lvlgpu.errors import InputError

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# OpenCV >= 4.11 decodes straight to RGB, saving a full-frame conversion per frame
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def _spng_decoder():
    """libspng's PNG decoder from imagecodecs (the ``png`` extra), or None where it is missing.

    It decodes the simulator's and the cameras' 8-bit RGB PNGs in 0.79-0.82x OpenCV's time on
    this machine (180 frames of 648x486: 1.25 s against 1.51 s, one thread), the same pixels.
    Frames are most of a scan's work on 2 cores (docs/bench.md), so this is most of what a run
    can gain. The private ``_spng`` module imports in 7 ms; the package's top level in 26 ms.
    """
    if not _SPNG:
        try:
            from imagecodecs._spng import spng_decode
        except ImportError:
            try:
                from imagecodecs import spng_decode
            except ImportError:
                spng_decode = None
        _SPNG.append(spng_decode)
    return _SPNG[0]


_SPNG: list = []  # [decoder or None], filled on first use (any thread: a list append is atomic)


def _decode_png_rgb(data: bytes) -> np.ndarray | None:
    """An 8-bit three-channel PNG decoded by libspng, or None: no libspng, or a PNG that is
    grey, has alpha or 16 bits (OpenCV converts those as it always has), or that libspng refuses
    (OpenCV then gives its verdict)."""
    return _rgb8(_spng_decoder() if data.startswith(_PNG_MAGIC) else None, data)


def _rgb8(decode, data: bytes) -> np.ndarray | None:
    """``decode(data)`` where it gives (H, W, 3) uint8; None where there is no decoder, it refuses
    the data (OpenCV then decides and words the error) or gives anything else."""
    if decode is None:
        return None
    try:
        img = decode(data)
    except Exception:  # noqa: BLE001 - any refusal: OpenCV decides and words the error
        return None
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        return None
    return img


def _jpeg_decoder():
    """libjpeg-turbo's decoder from imagecodecs (the ``png`` extra), or None where it is missing.

    It decodes FabScan Pi's 1640 x 1232 frames in 2.7 ms (dark, only the stripe) and 4.5 ms (lit)
    of CPU against OpenCV's 8.0 and 7.1 ms on this machine, the same pixels (imagecodecs bundles
    libjpeg-turbo 3.1, straight to RGB), and a scan's frames are decoded once each on 2 cores.
    """
    if not _JPEG:
        try:
            from imagecodecs._jpeg8 import jpeg8_decode
        except ImportError:
            try:
                from imagecodecs import jpeg8_decode
            except ImportError:
                jpeg8_decode = None
        _JPEG.append(jpeg8_decode)
    return _JPEG[0]


_JPEG: list = []  # [decoder or None], as _SPNG


def _decode_jpeg_rgb(data: bytes) -> np.ndarray | None:
    """An 8-bit colour JPEG decoded by libjpeg-turbo, or None: no decoder, not a JPEG, one with
    EXIF data (OpenCV turns the image as its orientation tag says; libjpeg does not), a grey or
    CMYK one, or one libjpeg refuses (OpenCV then gives its verdict)."""
    if not data.startswith(b"\xff\xd8") or b"Exif\x00" in data[:65536]:
        return None
    return _rgb8(_jpeg_decoder(), data)


def _looks_truncated(data: bytes) -> str | None:
    """Why an encoded PNG/JPEG is incomplete (OpenCV decodes truncated JPEGs silently)."""
    if data.startswith(_PNG_MAGIC):
        if b"IEND" not in data[-16:]:
            return "truncated PNG (no IEND chunk)"
    elif data.startswith(b"\xff\xd8"):
        if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
            return "truncated JPEG (no end-of-image marker)"
    return None


_ROTATE_CODES = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}
_FLIP_CODES = {"horizontal": 1, "vertical": 0}


def orient(img: np.ndarray, *, rotate: int = 0, flip: str = "none") -> np.ndarray:
    """An image as the camera's mounting says (CONVENTIONS.md, "Camera mounting"): turned by
    ``rotate`` degrees clockwise (as ``cv2.ROTATE_90_CLOCKWISE``), then flipped ("horizontal":
    left-right, "vertical": top-bottom). (H, W[, C]) in, (H', W'[, C]) out; the same array
    where nothing is asked."""
    if rotate:
        img = cv2.rotate(img, _ROTATE_CODES[rotate])
    if flip != "none":
        img = cv2.flip(img, _FLIP_CODES[flip])
    return img


def read_image_rgb(path: str | Path, *, expect_shape: tuple[int, int] | None = None,
                   rotate: int = 0, flip: str = "none") -> np.ndarray:
    """Read an 8-bit image as RGB, turned as the camera was mounted.

    Args:
        path: PNG or JPEG file.
        expect_shape: (H, W) the image must have as stored, if given.
        rotate, flip: the mounting (:func:`orient`), applied after the size check.

    Returns:
        (H, W, 3) uint8 RGB, (W, H, 3) after a turn by 90 or 270 degrees.

    Raises:
        InputError: missing, unreadable, truncated or wrong-sized file (the message names it).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError("missing frame file", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or exc})", path=path) from None
    if not data:
        raise InputError("empty image file", path=path)
    why = _looks_truncated(data)
    if why:
        raise InputError(why, path=path)
    img = _decode_png_rgb(data)
    if img is None:
        img = _decode_jpeg_rgb(data)
    if img is not None:
        return orient(_checked_shape(img, expect_shape, path), rotate=rotate, flip=flip)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR if _IMREAD_RGB is None else _IMREAD_RGB)
    if img is None:
        raise InputError("not a readable PNG/JPEG image", path=path)
    img = _checked_shape(img, expect_shape, path)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if _IMREAD_RGB is None else img
    return orient(img, rotate=rotate, flip=flip)


def _checked_shape(img: np.ndarray, expect_shape, path) -> np.ndarray:
    if expect_shape is not None and img.shape[:2] != tuple(expect_shape):
        raise InputError(f"frame is {img.shape[1]}x{img.shape[0]} px, scan.toml says "
                         f"{expect_shape[1]}x{expect_shape[0]}", path=path)
    return img


def encode_image(rgb_or_rgba: np.ndarray, suffix: str = ".png") -> bytes:
    """Encode (H, W, 3) RGB or (H, W, 4) RGBA uint8 (or (H, W) grey) to PNG/JPEG bytes."""
    img = np.asarray(rgb_or_rgba)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1] if suffix.lower() == ".png" else [cv2.IMWRITE_JPEG_QUALITY, 95]
    ok, buf = cv2.imencode(suffix, img, params)
    if not ok:
        raise InputError(f"cannot encode image as {suffix}")
    return buf.tobytes()


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB/RGBA image atomically (format by suffix)."""
    from lvlgpu.io.atomic import write_bytes_atomic

    path = Path(path)
    write_bytes_atomic(path, encode_image(image, path.suffix or ".png"))


def write_float_tiff(path: str | Path, image: np.ndarray) -> None:
    """Write a (H, W) float32 image (NaN kept) as TIFF, atomically."""
    from lvlgpu.io.atomic import write_bytes_atomic

    img = np.ascontiguousarray(image, dtype=np.float32)
    ok, buf = cv2.imencode(".tiff", img)
    if not ok:
        raise InputError("cannot encode float TIFF", path=path)
    write_bytes_atomic(path, buf.tobytes())


def read_float_tiff(path: str | Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("not a readable TIFF", path=path)
    return img
