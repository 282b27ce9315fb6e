"""How the sinks store images: ``raw`` (lossless), ``jpeg`` (one JPEG per frame) or ``h264`` (one H.264
stream per image entity / topic and clip, one sample per frame).

* ``jpeg``: Pillow, quality :data:`JPEG_QUALITY`, 4:2:0 chroma; each frame decodes on its own.
* ``h264``: libx264 (PyAV, one thread), no B-frames, one GOP per stream (the first sample is the IDR keyframe
  carrying SPS/PPS), Annex B byte stream, yuv420p at CRF :data:`H264_CRF`; samples decode in order.
* Float maps (α_t, m_t, |error|) are lossless float32 in ``raw``; in ``jpeg``/``h264`` they are
  quantized to uint8 over their colour map's range (:func:`quantize`: 256 levels, values past the
  range clip, as the colour map saturates there) and kept lossless from then on (never JPEG/H.264).

Metrics are computed upstream on the lossless frames; these encodings only change what is stored.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Sequence
from typing import Literal

import numpy as np

ImageMode = Literal["raw", "jpeg", "h264"]
IMAGE_MODES: tuple[ImageMode, ...] = ("raw", "jpeg", "h264")
JPEG_QUALITY = 90
H264_CRF = 18
H264_OPTIONS = {"bf": "0", "preset": "veryfast", "tune": "zerolatency", "crf": str(H264_CRF), "threads": "1"}


def check_mode(mode: str) -> ImageMode:
    """``mode`` if it is one of :data:`IMAGE_MODES`, else ``ValueError`` naming them."""
    if mode not in IMAGE_MODES:
        raise ValueError(f"images must be one of {', '.join(IMAGE_MODES)}, got {mode!r}")
    return mode  # type: ignore[return-value]


def encode_jpeg(image: np.ndarray) -> bytes:
    """uint8 (H, W, 3) → JPEG bytes at :data:`JPEG_QUALITY`."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes → uint8 (H, W, 3); ``ValueError`` if they are not a JPEG."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format != "JPEG":
                raise ValueError(f"expected a JPEG, got {im.format}")
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"not a decodable JPEG ({err})") from None


def encode_h264(frames: np.ndarray, fps: float = 30.0) -> list[bytes]:
    """uint8 (N, H, W, 3) → N Annex B samples, one per frame in order, the first an IDR keyframe.
    H and W must be even (yuv420p)."""
    from fractions import Fraction

    import av

    num, h, w = frames.shape[:3]
    if h % 2 or w % 2:
        raise ValueError(f"H.264 (yuv420p) needs an even image size, got {w}x{h}")
    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = w, h, "yuv420p"
    ctx.time_base = Fraction(1, 1000)
    ctx.framerate = Fraction(round(fps * 1000), 1000)
    ctx.gop_size = max(num, 1)
    ctx.options = dict(H264_OPTIONS)
    packets = []
    for i, img in enumerate(frames):
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        frame.pts = i
        packets += ctx.encode(frame)  # type: ignore[arg-type]
    packets += ctx.encode(None)  # type: ignore[arg-type]
    samples = [bytes(p) for p in packets]
    if len(samples) != num or (num and not packets[0].is_keyframe):
        raise RuntimeError(f"libx264 gave {len(samples)} samples for {num} frames")
    return samples


class H264Decoder:
    """Decodes one stream's samples in order, one frame per sample (no B-frames, so no delay)."""

    def __init__(self) -> None:
        import av

        self._ctx = av.CodecContext.create("h264", "r")
        self._error = av.error.FFmpegError

    def decode(self, sample: bytes) -> np.ndarray:
        """One Annex B sample → uint8 (H, W, 3); ``ValueError`` if it gives no single frame."""
        import av

        try:
            frames = self._ctx.decode(av.Packet(sample))  # type: ignore[attr-defined]
        except self._error as err:
            raise ValueError(f"H.264 sample does not decode ({err})") from None
        if len(frames) != 1:
            raise ValueError(f"an H.264 sample gave {len(frames)} frames, expected 1")
        return frames[0].to_ndarray(format="rgb24")  # type: ignore[union-attr]


def decode_h264(samples: Iterable[bytes]) -> np.ndarray:
    """Samples of one stream (keyframe first) → uint8 (N, H, W, 3)."""
    dec = H264Decoder()
    return np.stack([dec.decode(s) for s in samples])


def quantize(values: np.ndarray, value_range: Sequence[float] = (0.0, 1.0)) -> np.ndarray:
    """float map → uint8: ``value_range`` onto 0..255 (rounded; outside it clips)."""
    lo, hi = float(value_range[0]), float(value_range[1])
    scaled = (np.asarray(values, np.float32) - lo) * np.float32(255.0 / (hi - lo))
    return np.clip(np.rint(scaled), 0, 255).astype(np.uint8)


def dequantize(levels: np.ndarray, value_range: Sequence[float] = (0.0, 1.0)) -> np.ndarray:
    """uint8 levels from :func:`quantize` → float32 values in ``value_range``."""
    lo, hi = float(value_range[0]), float(value_range[1])
    return (levels.astype(np.float32) * np.float32((hi - lo) / 255.0) + np.float32(lo)).astype(np.float32)
