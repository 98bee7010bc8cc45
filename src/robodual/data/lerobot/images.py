"""PNG codec for ``image`` features (HF datasets' Image storage: ``{"bytes", "path"}`` structs)."""

from __future__ import annotations

import io

import numpy as np


def encode_png(img: np.ndarray, compress_level: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img, mode=None).save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an encoded image (any format PIL reads)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if im.mode != "RGB":
            im = im.convert("RGB")
        return np.asarray(im)
