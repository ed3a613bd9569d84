"""Camera pixels -> what the model sees: the one conversion and resize rule of this project.

Training and the vehicle must see the same pixels, so the bag reader (``offroad_vla_training
.bags``), the planner node and the planner all go through this module:

- **raw** ``sensor_msgs/Image`` -> (H, W, 3) uint8 RGB (``image_to_rgb``): rgb8, bgr8, rgba8,
  bgra8, mono8 / 8UC1, 8UC3, mono16 / 16UC1 (linear 16 -> 8 bit, rounded: 65535 -> 255, in
  either byte order), the four 8-bit Bayer patterns and YUV 4:2:2 (UYVY, YUYV); encoding names
  are matched case-insensitively;
- **compressed** JPEG / PNG bytes -> RGB (``decode_compressed``) with Pillow, exactly as the
  training collator opens the extracted image files (``PIL.Image.open(...).convert('RGB')``);
- **resize**: ``fit_pixel_budget`` shrinks an image (aspect kept, bicubic) to the adapter's
  pixel budget; the training collator and ``VlaPlanner`` both apply it, so the node hands the
  planner full-size RGB and the planner resizes it as training did.

Checks that need no decoding are separate (``check_raw``, ``check_compressed``), so a node can
reject a hostile message in its callback before any pixel is touched: header fields against the
data size, and JPEG/PNG dimensions read from the file header (Pillow's lazy ``Image.open``)
against ``MAX_IMAGE_SIDE``, ``MAX_IMAGE_PIXELS`` and a plausible compression ratio
(``MAX_PIXELS_PER_BYTE``: a 69-byte PNG cannot hold 30000x30000 pixels). Every failure raises
:class:`InvalidImageError` with a ``kind`` (one of ``REJECT_KINDS``) for counting.

numpy, Pillow and (only for Bayer/YUV) OpenCV; no ROS, no torch.
"""
from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass
from typing import Optional

import numpy as np

# Largest side accepted; beyond it a header is corrupt rather than a camera.
MAX_IMAGE_SIDE = 16384
# Largest image accepted (50 MP: an 8K frame is 33 MP); its RGB copy is 150 MB.
MAX_IMAGE_PIXELS = 50 * 2 ** 20
# Pixels one byte of JPEG/PNG data can plausibly hold. Deflate tops out near 1032:1, so even
# a 1-bit PNG stays under ~8.3k pixels per byte; a Huffman JPEG needs at least a bit per 8x8
# block (512 pixels per byte). A header claiming more is a lie (a decompression bomb).
MAX_PIXELS_PER_BYTE = 16384

COMPRESSED_FORMATS = ('jpeg', 'png')
_JPEG_MAGIC = b'\xff\xd8\xff'
_JPEG_EOI = b'\xff\xd9'
_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'

# Why a message was refused, for counting (diagnostics report one counter per kind).
REJECT_KINDS = (
    'encoding',     # raw encoding not supported
    'size',         # width/height zero, absurd or implausible for the data
    'step',         # row stride inconsistent with width and encoding
    'data_size',    # data length != step * height
    'empty',        # no data at all
    'container',    # compressed data that is neither JPEG nor PNG
    'header',       # JPEG/PNG header unreadable or cut short
    'truncated',    # JPEG without its end-of-image marker
    'decode',       # header fine, pixel data undecodable
)

# encoding (lower case) -> (channels, bytes per channel)
RAW_ENCODINGS = {
    'rgb8': (3, 1), '8uc3': (3, 1), 'bgr8': (3, 1), 'rgba8': (4, 1), 'bgra8': (4, 1),
    'mono8': (1, 1), '8uc1': (1, 1), 'mono16': (1, 2), '16uc1': (1, 2),
    'bayer_rggb8': (1, 1), 'bayer_bggr8': (1, 1), 'bayer_gbrg8': (1, 1), 'bayer_grbg8': (1, 1),
    'yuv422': (2, 1), 'uyvy': (2, 1), 'yuv422_yuy2': (2, 1), 'yuyv': (2, 1),
}
# cv_bridge's naming: ROS bayer_rggb8 is OpenCV's BayerBG, and so on (looked up lazily).
_CV2_CODES = {'bgr8': 'COLOR_BGR2RGB', 'bgra8': 'COLOR_BGRA2RGB', 'rgba8': 'COLOR_RGBA2RGB',
              'mono8': 'COLOR_GRAY2RGB', '8uc1': 'COLOR_GRAY2RGB',
              'bayer_rggb8': 'COLOR_BayerBG2RGB', 'bayer_bggr8': 'COLOR_BayerRG2RGB',
              'bayer_gbrg8': 'COLOR_BayerGR2RGB', 'bayer_grbg8': 'COLOR_BayerGB2RGB',
              'yuv422': 'COLOR_YUV2RGB_UYVY', 'uyvy': 'COLOR_YUV2RGB_UYVY',
              'yuv422_yuy2': 'COLOR_YUV2RGB_YUY2', 'yuyv': 'COLOR_YUV2RGB_YUY2'}


class InvalidImageError(ValueError):
    """A camera message that cannot be turned into an RGB image (the message says why).

    ``kind`` is one of ``REJECT_KINDS``.
    """

    def __init__(self, message: str, kind: str = 'decode') -> None:
        super().__init__(message)
        self.kind = kind


def check_size(width: int, height: int) -> None:
    """Raise (kind ``size``) unless ``width`` x ``height`` is a plausible camera image."""
    if width <= 0 or height <= 0:
        raise InvalidImageError(f'empty image: width {width}, height {height}', 'size')
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
        raise InvalidImageError(f'image size {width}x{height} exceeds {MAX_IMAGE_SIDE} pixels',
                                'size')
    if width * height > MAX_IMAGE_PIXELS:
        raise InvalidImageError(f'image size {width}x{height} exceeds {MAX_IMAGE_PIXELS} '
                                f'pixels in all', 'size')


# ---------------------------------------------------------------------------- raw images

@dataclass(frozen=True)
class RawLayout:
    """A raw image's checked geometry: ``check_raw`` made sure the data fits it."""

    height: int
    width: int
    encoding: str     # lower case
    step: int
    channels: int
    itemsize: int
    bigendian: bool


def check_raw(height: int, width: int, encoding: str, step: int, size: int,
              is_bigendian: bool = False, exact_size: bool = True) -> RawLayout:
    """Validate a raw image's header fields against its data size (no pixel is read).

    ``exact_size``: the data must be exactly ``step * height`` bytes (what a well-formed
    message has); False accepts trailing bytes, as the bag reader always has.

    Raises:
        InvalidImageError: unsupported encoding; width/height zero or absurd; step smaller
            than a row; data size wrong. (An odd step of 16-bit rows is fine: rows are copied
            before they are read as 16-bit values.)
    """
    enc = str(encoding).lower()
    if enc not in RAW_ENCODINGS:
        raise InvalidImageError(f'unsupported encoding {encoding!r}; supported: '
                                f'{sorted(RAW_ENCODINGS)}', 'encoding')
    channels, itemsize = RAW_ENCODINGS[enc]
    height, width, step = int(height), int(width), int(step)
    check_size(width, height)
    if channels == 2 and width % 2:
        raise InvalidImageError(f'{encoding} needs an even width, got {width}', 'size')
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise InvalidImageError(f'step {step} is smaller than one row of {width} {encoding} '
                                f'pixels ({row_bytes} bytes)', 'step')
    if size != step * height and (exact_size or size < step * height):
        raise InvalidImageError(f'data has {size} bytes, but step {step} x height {height} = '
                                f'{step * height}', 'data_size')
    return RawLayout(height, width, enc, step, channels, itemsize, bool(is_bigendian))


def raw_to_rgb(layout: RawLayout, data) -> np.ndarray:
    """Convert raw pixel data laid out as ``layout`` to a contiguous, writeable (H, W, 3) uint8
    RGB array.

    ``data``: bytes, bytearray, memoryview, array.array or a uint8 numpy array. Writeable
    packed rgb8 data is returned as a view (no copy); read-only data (bytes, a bag's CDR
    buffer) is copied. Alpha is dropped; mono16 is scaled with rounding,
    ``(v * 255 + 32767) // 65535``.
    """
    rgb = _raw_to_rgb(layout, data)
    return rgb if rgb.flags.writeable else rgb.copy()


def _raw_to_rgb(layout: RawLayout, data) -> np.ndarray:
    buf = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    h, w, enc = layout.height, layout.width, layout.encoding
    rows = buf[:layout.step * h].reshape(h, layout.step)
    rows = rows[:, :w * layout.channels * layout.itemsize]
    if layout.itemsize == 2:
        order = '>' if layout.bigendian else '<'
        pixels = np.ascontiguousarray(rows).view(np.dtype(order + 'u2'))
        # OpenCV's 16-to-8-bit conversion truncates; this rounds (what training saw).
        src = ((pixels.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
        enc = 'mono8'
    else:
        px = rows.reshape(h, w, layout.channels)
        if enc in ('rgb8', '8uc3'):
            return np.ascontiguousarray(px)
        src = np.ascontiguousarray(px[..., 0] if layout.channels == 1 else px)
    import cv2

    try:
        return cv2.cvtColor(src, getattr(cv2, _CV2_CODES[enc]))
    except cv2.error as exc:
        raise InvalidImageError(f'could not convert {w}x{h} {enc} pixels: {exc}',
                                'decode') from exc


def image_to_rgb(msg, exact_size: bool = True) -> np.ndarray:
    """A raw ``sensor_msgs/Image`` (or anything with its fields: rosbags messages, the bag
    reader's ``CdrImage``) -> contiguous (H, W, 3) uint8 RGB. See ``check_raw``."""
    data = msg.data
    size = data.size if isinstance(data, np.ndarray) else len(data)
    layout = check_raw(msg.height, msg.width, msg.encoding, msg.step, size,
                       bool(getattr(msg, 'is_bigendian', 0)), exact_size=exact_size)
    return raw_to_rgb(layout, data)


# ---------------------------------------------------------------------------- compressed

@dataclass(frozen=True)
class CompressedHeader:
    """What a JPEG/PNG header says, read without decoding the pixels."""

    format: str   # 'jpeg' or 'png'
    width: int
    height: int


def compressed_format(data: bytes) -> Optional[str]:
    """'jpeg' or 'png' from the data's signature (not the free-form ``format`` string that
    drivers fill inconsistently: ``jpeg``, ``rgb8; jpeg compressed bgr8``, ...), else None."""
    if data[:3] == _JPEG_MAGIC:
        return 'jpeg'
    if data[:8] == _PNG_MAGIC:
        return 'png'
    return None


def check_compressed(data: bytes, fmt: str = '') -> CompressedHeader:
    """Validate JPEG/PNG bytes from their header alone (tens of microseconds, no decode).

    A JPEG without its end-of-image marker is refused: libjpeg would fill the missing part of
    a truncated frame with grey. ``fmt`` (the message's format string) only goes into messages.

    Raises:
        InvalidImageError: empty data, another container (e.g. ``compressedDepth``), a
            truncated JPEG, an unreadable header, or dimensions that are absurd or more than
            the data could hold.
    """
    if not data:
        raise InvalidImageError(f'compressed image (format {fmt!r}) has no data', 'empty')
    kind = compressed_format(data)
    if kind is None:
        raise InvalidImageError(f'compressed data (format {fmt!r}) is neither JPEG nor PNG; '
                                f'supported: {COMPRESSED_FORMATS}', 'container')
    if kind == 'jpeg' and not data.rstrip(b'\x00').endswith(_JPEG_EOI):
        raise InvalidImageError(f'JPEG data ({len(data)} bytes) is truncated: no end-of-image '
                                f'marker', 'truncated')
    from PIL import Image

    try:
        with warnings.catch_warnings():
            # The size is judged below; Pillow's own bomb check would only warn or raise.
            warnings.simplefilter('ignore', Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data), formats=['JPEG' if kind == 'jpeg' else 'PNG']
                            ) as image:
                width, height = image.size
    except Image.DecompressionBombError as exc:
        raise InvalidImageError(f'{kind.upper()} header claims an absurd size: {exc}',
                                'size') from exc
    except Exception as exc:  # noqa: BLE001 - any parser failure means a bad header
        raise InvalidImageError(f'could not decode the {kind.upper()} header of {len(data)} '
                                f'bytes ({fmt!r}): {type(exc).__name__}: {exc}',
                                'header') from exc
    check_size(width, height)
    if width * height > MAX_PIXELS_PER_BYTE * len(data):
        raise InvalidImageError(
            f'{kind.upper()} header claims {width}x{height} pixels in {len(data)} bytes, more '
            f'than any real image compresses to ({MAX_PIXELS_PER_BYTE} pixels per byte)',
            'size')
    return CompressedHeader(kind, width, height)


def decode_compressed(data: bytes, fmt: str = '',
                      header: Optional[CompressedHeader] = None) -> np.ndarray:
    """JPEG/PNG bytes -> contiguous (H, W, 3) uint8 RGB, decoded as training opens its images
    (``PIL.Image.open(...).convert('RGB')``); grey and palette images become three channels.

    ``header``: the result of ``check_compressed`` on the same bytes, when already made.

    Raises:
        InvalidImageError: see ``check_compressed``; kind ``decode`` for pixel data that
            cannot be decoded or disagrees with the header.
    """
    if header is None:
        header = check_compressed(data, fmt)
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data), formats=[header.format.upper()]) as image:
            rgb = np.asarray(image.convert('RGB'))
    except Exception as exc:  # noqa: BLE001 - truncated/corrupt data in any form
        raise InvalidImageError(f'could not decode {len(data)} bytes of {fmt or header.format!r}'
                                f' data: {type(exc).__name__}: {exc}', 'decode') from exc
    if rgb.shape != (header.height, header.width, 3):
        raise InvalidImageError(f'decoded {header.format.upper()} has shape {rgb.shape}, its '
                                f'header said {header.width}x{header.height}', 'decode')
    return np.ascontiguousarray(rgb)


# ---------------------------------------------------------------------------- resize

def fit_pixel_budget(image, max_pixels: Optional[int]):
    """Shrink a PIL image (aspect ratio kept, bicubic) so width * height <= ``max_pixels``.

    The one resize rule: the training collator and the planner both call it, so the model sees
    images at the size it was trained on (the paper used 65,536 pixels; the adapter's
    ``answer_format.json`` says which). Smaller images and ``max_pixels=None`` are returned
    unchanged.
    """
    from PIL import Image

    if max_pixels is None:
        return image
    if max_pixels <= 0:
        raise ValueError(f'max_pixels must be > 0, got {max_pixels}')
    width, height = image.size
    if width * height <= max_pixels:
        return image
    scale = math.sqrt(max_pixels / float(width * height))
    return image.resize((max(1, int(width * scale)), max(1, int(height * scale))),
                        Image.BICUBIC)


def model_image(rgb: np.ndarray, max_pixels: Optional[int]):
    """(H, W, 3) uint8 RGB -> the PIL image the model gets under a pixel budget (what
    ``VlaPlanner`` and the training collator do to an array)."""
    from PIL import Image

    return fit_pixel_budget(Image.fromarray(np.ascontiguousarray(rgb)).convert('RGB'),
                            max_pixels)
