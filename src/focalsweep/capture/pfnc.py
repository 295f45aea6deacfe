"""GenICam pixel formats decoded by their PFNC definition (Pixel Format Naming Convention 2.x).

A format name says the colour filter (Mono, BayerRG / BG / GR / GB: the 2x2 pattern from the first
pixel), the bits per pixel and the packing:

- unpacked (``Mono8``, ``BayerRG12``, ``Mono16``): one pixel per 8- or 16-bit little-endian container,
  the value in the low bits; the white level is 2**bits - 1 (4095 for 12 bits, not 65535);
- ``p`` (``Mono10p``, ``BayerRG12p``): PFNC's LSB-first bit packing, pixels contiguous across the
  image: 4 pixels in 5 bytes (10p), 2 in 3 bytes (12p), 4 in 7 bytes (14p);
- ``Packed`` (``Mono12Packed``, ``BayerGR10Packed``): the GigE Vision 1.x packing, 2 pixels in 3
  bytes: byte 0 holds pixel 0's high bits, byte 2 pixel 1's, byte 1 both low nibbles (pixel 0 in
  bits 0-3, pixel 1 in bits 4-7; for 10 bits the low two bits at 0-1 and 4-5).

``decode(data, width, height, fmt)`` gives uint8 / uint16 counts; ``encode`` is its inverse (the
simulated camera produces its frames in any of these formats, so the decoding is exercised without
hardware). A format not listed here is refused by name, never guessed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

# The 2x2 pattern from the first pixel: BayerRG8 is R G / G B. (OpenCV names the same data
# "BayerBG": its codes count from the second row and column, hence the classic red/blue swap when
# BayerRG8 frames go through cv2.COLOR_BayerRG2RGB.)
GENICAM_CFA = {"BayerRG": "RGGB", "BayerBG": "BGGR", "BayerGR": "GRBG", "BayerGB": "GBRG"}

_NAME = re.compile(r"^(Mono|BayerRG|BayerBG|BayerGR|BayerGB)(8|10|12|14|16)(p|Packed)?$")
_PACKED_BITS = {"p": (10, 12, 14), "Packed": (10, 12)}


@dataclass(frozen=True)
class PixelFormat:
    name: str
    bits: int  # significant bits per pixel
    packing: str  # "none", "p" (PFNC LSB packing) or "Packed" (GigE Vision 1.x)
    cfa: str | None  # RGGB, BGGR, GRBG, GBRG or None (mono)

    @property
    def white_level(self) -> int:
        return 2**self.bits - 1

    @property
    def dtype(self):
        return np.uint8 if self.bits == 8 else np.uint16

    def nbytes(self, width: int, height: int) -> int:
        """Bytes of one image (PFNC packs across line ends; GigE Vision Packed works on pixel pairs)."""
        n = width * height
        if self.packing == "none":
            return n * (1 if self.bits == 8 else 2)
        if self.packing == "Packed":
            return 3 * ((n + 1) // 2)
        return (n * self.bits + 7) // 8


def pixel_format(name: str) -> PixelFormat:
    m = _NAME.match(str(name))
    if not m or (m.group(3) and int(m.group(2)) not in _PACKED_BITS[m.group(3)]):
        raise ConfigError(f"pixel format {name!r} is not one focalsweep decodes; use Mono or Bayer{{RG,BG,GR,GB}} with 8, 10, "
                          "12, 14 or 16 bits, unpacked, PFNC-packed (10p, 12p, 14p) or GigE Vision Packed (10Packed, "
                          "12Packed), and set the camera's PixelFormat to one of them.")
    kind, bits, packing = m.group(1), int(m.group(2)), m.group(3) or "none"
    return PixelFormat(str(name), bits, packing, None if kind == "Mono" else GENICAM_CFA[kind])


def decode(data: bytes, width: int, height: int, fmt: str | PixelFormat) -> np.ndarray:
    """Raw counts (height, width) of one image in pixel format *fmt* (trailing bytes ignored:
    transports pad payloads)."""
    pf = fmt if isinstance(fmt, PixelFormat) else pixel_format(fmt)
    n, need = width * height, pf.nbytes(width, height)
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size < need:
        raise ConfigError(f"a {width} x {height} {pf.name} image needs {need} bytes, the buffer has {buf.size}: "
                          "the frame is truncated or its size or format is wrong.")
    buf = buf[:need]
    if pf.packing == "none":
        out = buf.view("<u2").astype(np.uint16) if pf.bits > 8 else buf.copy()
    elif pf.packing == "Packed":
        b = buf.reshape(-1, 3).astype(np.uint16)
        low = pf.bits - 8
        mask = (1 << low) - 1
        out = np.empty(b.shape[0] * 2, np.uint16)
        out[0::2] = (b[:, 0] << low) | (b[:, 1] & mask)
        out[1::2] = (b[:, 2] << low) | ((b[:, 1] >> 4) & mask)
    else:  # PFNC p: a little-endian bit stream, pixel k in bits [k*bits, (k+1)*bits)
        bitstream = np.unpackbits(buf, bitorder="little")[: n * pf.bits].reshape(n, pf.bits)
        out = (bitstream.astype(np.uint16) << np.arange(pf.bits, dtype=np.uint16)).sum(axis=1, dtype=np.uint16)
    out = out[:n]
    if pf.bits not in (8, 16) and int(out.max(initial=0)) > pf.white_level:
        raise ConfigError(f"a {pf.name} image holds values above {pf.white_level}: the data are not {pf.name} "
                          "(check the camera's PixelFormat).")
    return out.reshape(height, width).astype(pf.dtype, copy=False)


def encode(counts: np.ndarray, fmt: str | PixelFormat) -> bytes:
    """The bytes a camera sends for *counts* (height, width) in *fmt*; the inverse of decode."""
    pf = fmt if isinstance(fmt, PixelFormat) else pixel_format(fmt)
    v = np.asarray(counts).reshape(-1)
    if v.size and (int(v.min()) < 0 or int(v.max()) > pf.white_level):
        raise ConfigError(f"counts outside 0-{pf.white_level} cannot be written as {pf.name}.")
    v = v.astype(np.uint16)
    if pf.packing == "none":
        return v.astype(np.uint8).tobytes() if pf.bits == 8 else v.astype("<u2").tobytes()
    if pf.packing == "Packed":
        if v.size % 2:
            v = np.append(v, 0)
        low = pf.bits - 8
        mask = (1 << low) - 1
        p0, p1 = v[0::2], v[1::2]
        out = np.stack([p0 >> low, (p0 & mask) | ((p1 & mask) << 4), p1 >> low], axis=1)
        return out.astype(np.uint8).tobytes()
    bits = ((v[:, None] >> np.arange(pf.bits, dtype=np.uint16)) & 1).astype(np.uint8).reshape(-1)
    return np.packbits(bits, bitorder="little").tobytes()
