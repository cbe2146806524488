"""Which clip images are missing or unusable: one existence check per unique path, and optionally one cheap
validity check (JPEG/PNG markers) or a full decode, before any clip that shows them is written."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from kept_lib.clips.config import ClipsConfig
from kept_lib.dataset.paths import RootedPaths
from kept_lib.engine.stage_api import StageInputError

_JPEG_SOI, _JPEG_EOI = b"\xff\xd8\xff", b"\xff\xd9"
_PNG_SIG, _PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND"


def missing_paths(dataroot: Path, paths: np.ndarray) -> set[str]:
    """The relative paths among ``paths`` with no file under ``dataroot`` (one stat per unique path)."""
    unique = pd.unique(paths.reshape(-1))
    root = os.fspath(dataroot)
    exists = np.fromiter((os.path.exists(os.path.join(root, p)) for p in unique), dtype=bool, count=len(unique))
    return set(unique[~exists].tolist())


def image_problem(path: str, mode: str) -> str | None:
    """Why the image file at ``path`` is unusable, or None if it passes the check.

    Args:
        path: an existing file.
        mode: ``"header"``: the JPEG start (SOI) and end (EOI) markers, or the PNG signature and IEND
            chunk; two small reads per file, so a truncated or random-bytes file is caught at nuScenes
            trainval scale. Other formats get PIL's header parse. ``"decode"``: a full PIL decode.
    """
    if mode == "decode":
        from PIL import Image

        try:
            with Image.open(path) as im:
                im.load()
        except Exception as e:  # PIL raises OSError, SyntaxError, ValueError, DecompressionBombError ...
            return f"does not decode ({type(e).__name__}: {e})"
        return None
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - 32))
            tail = f.read(32)
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    if not head:
        return "is empty (0 bytes)"
    if head.startswith(_JPEG_SOI[:2]):
        if not head.startswith(_JPEG_SOI):
            return "has a damaged JPEG header"
        if _JPEG_EOI not in tail:
            return "is a truncated JPEG (no end-of-image marker)"
        return None
    if head.startswith(_PNG_SIG):
        return None if _PNG_IEND in tail else "is a truncated PNG (no IEND chunk)"
    from PIL import Image

    try:
        with Image.open(path):  # header only
            return None
    except Exception as e:
        return f"is not an image PIL can read ({type(e).__name__})"


def bad_images(dataroot: Path, paths: np.ndarray, missing: set[str], mode: str) -> dict[str, str]:
    """Relative path -> problem, for the existing images among ``paths`` that fail ``image_problem``."""
    root = os.fspath(dataroot)
    out = {}
    for p in pd.unique(paths.reshape(-1)):
        if p in missing:
            continue
        problem = image_problem(os.path.join(root, p), mode)
        if problem:
            out[p] = problem
    return out


def find_bad_images(dataroot: Path | None, paths: np.ndarray, cfg: ClipsConfig) -> tuple[set[str], dict[str, str]]:
    """The missing and the corrupt images among ``paths`` (relative to ``dataroot``).

    Args:
        dataroot: the nuScenes dataroot.
        paths: ``(P,)`` relative image paths, repeats allowed.
        cfg: ``verify_images`` picks the validity check ("none": existence only); under
            ``on_missing_image="fail"`` the first bad image raises.

    Returns:
        (missing relative paths, relative path -> problem for the existing but corrupt ones).

    Raises:
        StageInputError: no dataroot; a path leaves the dataroot ('..', absolute, a symlink out of it,
            kept_lib.dataset.paths); or an image is missing or corrupt under ``on_missing_image="fail"``
            (the message names the first such path and the counts).
    """
    if dataroot is None:
        raise StageInputError("extract_clips needs the dataroot to check images (or on_missing_image='ignore')")
    # before any stat or read: a filename of the dataroot's tables that leads out of it stops the stage
    RootedPaths(dataroot).check_all(paths.reshape(-1), f"{dataroot}: sample_data.json, field filename")
    missing = missing_paths(Path(dataroot), paths)
    n_missing = len(missing)
    if missing and cfg.on_missing_image == "fail":
        first = sorted(missing)[0]
        raise StageInputError(
            f"image {os.path.join(os.fspath(dataroot), first)} is missing ({n_missing} of {len(set(paths))} "
            "clip images missing); set clips.on_missing_image='skip' to drop those clips"
        )
    corrupt = {} if cfg.verify_images == "none" else bad_images(Path(dataroot), paths, missing, cfg.verify_images)
    n_corrupt = len(corrupt)
    if corrupt and cfg.on_missing_image == "fail":
        first = sorted(corrupt)[0]
        raise StageInputError(
            f"image {os.path.join(os.fspath(dataroot), first)} {corrupt[first]} ({n_corrupt} corrupt clip images, "
            f"clips.verify_images={cfg.verify_images!r}); set clips.on_missing_image='skip' to drop those clips"
        )
    return missing, corrupt
