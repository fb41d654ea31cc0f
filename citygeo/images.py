"""Reading image files, bounded: the one place citygeo decodes an image a user gives it.

An image file may be crafted: a PNG header may declare 65535 x 65535 pixels over a few bytes of data (a
decompression bomb), a text chunk may inflate to gigabytes, a JPEG may be renamed ``.png``. So
:func:`read_image`

* checks the real format by its magic bytes (:func:`sniff`), never by the suffix, against the formats the
  caller accepts (a lossy JPEG is no edge image);
* reads the size from the header before anything is decoded, and refuses more than ``max_pixels`` pixels
  (:data:`MAX_PIXELS`), fewer than :data:`MIN_SIZE` (32x24) a side, or a size other than ``expect`` (width,
  height);
* for a PNG walks its chunk headers first (no decompression): IHDR first, chunks within the file, text
  chunks (``tEXt``, ``zTXt``, ``iTXt``) at most :data:`MAX_TEXT_BYTES` in all; Pillow's own limits
  (``MAX_TEXT_CHUNK``, the decompression-bomb check) stay on;
* turns every failure (Pillow's ``DecompressionBombError``, ``ValueError: Decompressed data too large``,
  truncated data, ...) into one :class:`CityGeoError` naming the file.

It returns a :class:`Picture` (the pixels as numpy, Pillow's mode, the format). Meant to grow: modes and
resizing for photo queries are added here, behind the same checks.
"""

from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError

MAX_PIXELS = 1 << 26
"""Largest image read (67 M pixels, 8192 x 8192), whatever the caller expects."""
MIN_SIZE = (32, 24)
"""Smallest image read, (width, height): a query no camera of the project could give (a 1x1 image) is refused."""
MAX_TEXT_BYTES = 1 << 20
"""Text chunks (metadata) a PNG may hold, in bytes as stored."""
MAX_CHUNKS = 1 << 16
MAGIC = {"png": (b"\x89PNG\r\n\x1a\n",), "jpeg": (b"\xff\xd8\xff",), "gif": (b"GIF87a", b"GIF89a"),
         "tiff": (b"II*\x00", b"MM\x00*"), "bmp": (b"BM",), "webp": (b"RIFF",)}
NAMES = {"png": "PNG", "jpeg": "JPEG", "gif": "GIF", "tiff": "TIFF", "bmp": "BMP", "webp": "WebP"}
TEXT_CHUNKS = (b"tEXt", b"zTXt", b"iTXt")
SUFFIXES = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".gif": "gif", ".tif": "tiff", ".tiff": "tiff",
            ".bmp": "bmp", ".webp": "webp"}
"""What a file's suffix claims; a file whose real format is another is refused (a renamed file is a mistake
that a careful tool names rather than guesses past)."""


@dataclass
class Picture:
    """A decoded image: ``pixels`` (h, w) or (h, w, bands), Pillow's ``mode``, the file's ``format``, and a
    palette image's colours (h, w, 4) RGBA (its ``pixels`` are then the palette indices)."""

    pixels: np.ndarray
    mode: str
    format: str
    rgba: np.ndarray | None = None


def sniff(head: bytes) -> str | None:
    """The format of a file from its first bytes (``png``, ``jpeg``, ...), None when unknown."""
    for name, magics in MAGIC.items():
        if any(head.startswith(m) for m in magics) and (name != "webp" or head[8:12] == b"WEBP"):
            return name
    return None


def _fail(what: str, problem: str) -> CityGeoError:
    return CityGeoError(f"{what}: {problem}")


def png_size(path: Path, what: str) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR, after walking every chunk header (see the module doc)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(8)
        pos, text, chunks, dims = 8, 0, 0, None
        while True:
            head = f.read(8)
            if len(head) < 8:
                raise _fail(what, "a truncated PNG (no IEND chunk)")
            length, ctype = struct.unpack(">I4s", head)
            if chunks == 0:
                if ctype != b"IHDR" or length != 13:
                    raise _fail(what, "a damaged PNG (its first chunk is not the IHDR header)")
                dims = struct.unpack(">II", f.read(8))
                f.seek(-8, 1)
            chunks += 1
            pos += 12 + length
            if pos > size:
                raise _fail(what, f"a truncated PNG (chunk {ctype!r} runs past the end of the file)")
            if ctype in TEXT_CHUNKS:
                text += length
                if text > MAX_TEXT_BYTES:
                    raise _fail(what, f"a PNG with more than {MAX_TEXT_BYTES >> 20} MiB of text chunks (metadata); "
                                "refused")
            if chunks > MAX_CHUNKS:
                raise _fail(what, f"a PNG of more than {MAX_CHUNKS} chunks; refused")
            if ctype == b"IEND":
                break
            f.seek(pos)
    assert dims is not None
    return dims


def read_image(path: str | Path, what: str | None = None, *, formats: tuple[str, ...] = ("png",),
               expect: tuple[int, int] | None = None, max_pixels: int = MAX_PIXELS,
               expected_by: str = "expected", min_size: tuple[int, int] = MIN_SIZE) -> Picture:
    """Decode an image file with the checks of the module doc; ``what`` names it in errors (``--edges x.png``),
    ``expect`` is the (width, height) it must have (``expected_by``: who wants it, for the message)."""
    from PIL import Image

    p = Path(path)
    what = what or str(p)
    if not p.is_file():
        raise _fail(what, "no such file")
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise _fail(what, f"cannot read ({exc.strerror or exc})") from None
    fmt = sniff(head)
    want = " or ".join(NAMES.get(f, f) for f in formats)
    if fmt not in formats:
        found = f"a {NAMES[fmt]} file" if fmt else "not an image file citygeo reads"
        named = f" (named {p.suffix})" if p.suffix else ""
        raise _fail(what, f"{found}{named}; expected a {want}")
    claimed = SUFFIXES.get(p.suffix.lower())
    if claimed is not None and claimed != fmt:
        real = next(k for k, v in SUFFIXES.items() if v == fmt)
        raise _fail(what, f"a {NAMES[fmt]} file (named {p.suffix}); expected a {want} named as what it is "
                          f"(rename it {p.stem}{real})")
    try:
        if fmt == "png":  # its size before Pillow sees it
            _check_size(what, *png_size(p, what), expect, max_pixels, expected_by, min_size)
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(p, formats=[NAMES[fmt].upper()]) as im:
                w, h = im.size  # the header only: nothing decoded yet
                _check_size(what, w, h, expect, max_pixels, expected_by, min_size)
                im.load()
                mode, pixels = im.mode, np.asarray(im)
                rgba = np.asarray(im.convert("RGBA")) if mode in ("P", "PA") else None
    except CityGeoError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise _fail(what, f"refused: {str(exc).split('.')[0]}") from None
    except ValueError as exc:
        if "MAX_TEXT" in str(exc):  # Pillow's limit on one text chunk's inflated size
            raise _fail(what, "a PNG text chunk (metadata) that inflates beyond Pillow's limit; refused") from None
        raise _fail(what, f"not a readable {want} ({_reason(exc)})") from None
    except (OSError, SyntaxError, EOFError, struct.error, MemoryError, Image.UnidentifiedImageError,
            TypeError) as exc:
        raise _fail(what, f"not a readable {want} ({_reason(exc)})") from None
    return Picture(pixels, mode, fmt, rgba)


def _check_size(what: str, w: int, h: int, expect: tuple[int, int] | None, max_pixels: int,
                expected_by: str = "expected", min_size: tuple[int, int] = MIN_SIZE) -> None:
    if w < 1 or h < 1 or w * h > max_pixels:
        raise _fail(what, f"{w}x{h} pixels; refused (at most {max_pixels} pixels are decoded)")
    if w < min_size[0] or h < min_size[1]:
        raise _fail(what, f"{w}x{h} pixels; refused: a query image needs at least {min_size[0]}x{min_size[1]} pixels")
    if expect is not None and (w, h) != tuple(expect):
        raise _fail(what, f"{w}x{h} pixels; {expected_by} {expect[0]}x{expect[1]}")


def _reason(exc: Any) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:160]
