"""Compression codecs for replay-buffer arrays.

Image arrays are stored one frame per chunk with a JPEG codec; low-dimensional arrays are
chunked along time with Blosc/zstd. ``register_codecs`` makes imagecodecs' numcodecs codecs
(``imagecodecs_jpeg``, ``imagecodecs_jpeg2k``, ...) known to numcodecs so stores written by
other tools (e.g. diffusion_policy's real-robot datasets) open. Outside diffpour, plain zarr
reads a store after ``imagecodecs.numcodecs.register_codecs()``.

Why JPEG (quality 90, libjpeg-turbo) for frames: on 240x320 crops of a photograph it
stores ~27 kB/frame (12 % of the raw 230 kB, PSNR ~36 dB) and decodes in ~0.3 ms, where
Jpeg2k level 50 (the codec of diffusion_policy's real datasets) takes ~48 kB and ~9 ms and
JPEG XL ~7 ms. A data loader decodes 9 frames per sample, so decode time bounds its
throughput. The in-memory copy keeps the JPEG bytes: 150 demos x 300 steps x 3 cameras
come to ~3.6 GB instead of 31 GB raw (benchmarks/bench_dataloader.py).
"""

from __future__ import annotations

import re

import numcodecs
import numcodecs.errors
import numpy as np
import zarr.errors
from numcodecs.abc import Codec

DEFAULT_JPEG_QUALITY = 90
DEFAULT_LOW_DIM_CHUNK_BYTES = 2**20  # ~1 MiB of raw data per low-dim chunk

_registered = False

# What numcodecs (zarr format 2) and zarr (format 3) raise for a codec nobody registered.
UNKNOWN_CODEC_ERRORS = (numcodecs.errors.UnknownCodecError, zarr.errors.UnknownCodecError)


class MissingCodecError(ValueError):
    """An array of a store is compressed with a codec this Python environment lacks."""


def register_codecs() -> None:
    """Register imagecodecs' numcodecs codecs (idempotent, cheap after the first call)."""
    global _registered
    if _registered:
        return
    import imagecodecs.numcodecs

    imagecodecs.numcodecs.register_codecs(verbose=False)
    _registered = True


def unknown_codec_name(error: Exception) -> str:
    """The codec an UNKNOWN_CODEC_ERRORS error is about (its message quotes it)."""
    found = re.search(r"'([^']+)'", str(error))
    return found.group(1) if found else str(error)


def missing_codec_fix(codec: str) -> str:
    """How to make ``codec`` known, for error messages."""
    if codec.startswith("imagecodecs_"):
        return (
            "it comes with imagecodecs: install it (pip install imagecodecs; a newer one if "
            "this one lacks the codec), then call imagecodecs.numcodecs.register_codecs() "
            "before opening the store (diffpour does this itself)"
        )
    return (
        "install the package that provides it and register it with numcodecs "
        "(numcodecs.register_codec) before opening the store"
    )


def is_image_array(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """(T, H, W, C) uint8 with 1, 3 or 4 channels is treated as a camera stream."""
    return (
        np.dtype(dtype) == np.uint8
        and len(shape) == 4
        and shape[-1] in (1, 3, 4)
        and shape[1] >= 8
        and shape[2] >= 8
    )


def jpeg_codec(quality: int = DEFAULT_JPEG_QUALITY) -> Codec:
    register_codecs()
    import imagecodecs.numcodecs

    return imagecodecs.numcodecs.Jpeg(level=quality)


def blosc_codec(clevel: int = 5) -> Codec:
    return numcodecs.Blosc(cname="zstd", clevel=clevel, shuffle=numcodecs.Blosc.SHUFFLE)


def default_chunks(shape: tuple[int, ...], dtype: np.dtype) -> tuple[int, ...]:
    """One frame per chunk for images; ~1 MiB time chunks for everything else."""
    shape = tuple(int(s) for s in shape)
    if is_image_array(shape, dtype):
        return (1, *shape[1:])
    row_bytes = max(1, int(np.prod(shape[1:], dtype=np.int64)) * np.dtype(dtype).itemsize)
    rows = max(1, DEFAULT_LOW_DIM_CHUNK_BYTES // row_bytes)
    return (rows, *shape[1:])


def default_compressor(shape: tuple[int, ...], dtype: np.dtype) -> Codec:
    if is_image_array(shape, dtype) and shape[-1] in (1, 3):
        return jpeg_codec()
    return blosc_codec()
