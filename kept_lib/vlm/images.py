"""Image files to model-ready PIL images: open, convert to RGB, resize to ``VLMConfig.image_size``.

Every image the prompts hold is loaded here (training and inference alike), and each carries a stable
key, ``Image.info[IMAGE_KEY] = "<path>@<w>x<h>"``, by which the caches of ``kept_lib.vlm.caches`` find
its processed pixels and vision features again.
"""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from kept_lib.engine.stage_api import StageInputError

#: PIL ``Image.info`` key under which loaded images carry a stable cache key (path @ size).
IMAGE_KEY = "kept_key"


def load_image(path: Path, size: tuple[int, int]) -> Image.Image:
    """Open an image as RGB and resize it to ``size`` = (width, height) (bilinear; JPEG draft decoding first).

    The result carries ``info[IMAGE_KEY] = "<path>@<w>x<h>"``, the key of the processed-pixel cache.

    Raises:
        StageInputError: the file is missing or unreadable.
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            # JPEG: decode at 1/2, 1/4 or 1/8 scale when the file is at least 2x ``size`` in both dimensions (a
            # 1600x900 CAM frame to 504x280 decodes at 800x450: docs/data-path.md); a smaller file (the synthetic
            # world's 192x108 to 56x56 or 96x96) decodes in full, as without it
            im.draft("RGB", tuple(size))
            img = im.convert("RGB")
    except FileNotFoundError:
        raise StageInputError(f"image file {path} does not exist") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        # UnidentifiedImageError / "image file is truncated" are OSErrors; some PIL plugins raise the others.
        raise StageInputError(f"image file {path} is not a readable image (corrupt or truncated?): {e}") from None
    if img.size != tuple(size):
        img = img.resize(tuple(size), Image.BILINEAR)
    img.info[IMAGE_KEY] = f"{path}@{size[0]}x{size[1]}"
    return img
