"""What the artifact store says when it cannot be used: ``StoreError`` and its one-line messages for a full,
read-only or misplaced store, including a full disk reported in a library's own words.
"""

from __future__ import annotations

import errno
import shutil
from pathlib import Path


class StoreError(RuntimeError):
    """The store cannot be used (read-only, full disk, a manifest pointing outside its folder...)."""


class StageContractError(RuntimeError):
    """A build did not write a file its stage declares (``@stage(outputs=...)``): a bug, not bad input."""


#: What libraries that do their own I/O say when the disk is full: tokenizers and safetensors (Rust) raise a
#: plain Exception carrying the OS message ("No space left on device (os error 28)", "StorageFull").
_NO_SPACE_WORDS = ("no space left on device", "os error 28", "storagefull", "disk quota exceeded", "os error 122")
#: Below this much free space on the store's disk, a stage's failure is taken for a full disk (torch.save
#: says "unexpected pos 576 vs 534" or "file write failed"; pyarrow and others have their own wording);
#: the message keeps the library's own words.
FULL_DISK_FREE_BYTES = 64 * 2**20


def require_free_space(folder: Path, needed_bytes: int, what: str) -> None:
    """Raise the store's "full" StoreError unless ``folder``'s disk has ``needed_bytes`` plus
    ``FULL_DISK_FREE_BYTES`` free: a stage that knows what it will write checks before the work, not after.

    Args:
        folder: where the files go (a stage's ``ctx.out_dir``).
        needed_bytes: what it will write (0: only the margin every build needs).
        what: what is written, for the message ("stage 'stage_a''s merged model").
    """
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # no answer: the write itself will tell
    if free < needed_bytes + FULL_DISK_FREE_BYTES:
        need = f"{what} needs {needed_bytes / 2**20:,.0f} MiB + {FULL_DISK_FREE_BYTES // 2**20} MiB to spare"
        raise StoreError(f"the artifact store's disk ({folder}) is full: {free / 2**20:,.1f} MiB free, {need}; "
                         "free space or set KEPT_ARTIFACTS")


def disk_full_error(root: Path, exc: BaseException) -> StoreError | None:
    """The store's one-line "full" error if ``exc`` (or an exception it came from) is the disk filling up,
    else None: an OSError with ENOSPC / EDQUOT anywhere in its chain, a message in ``_NO_SPACE_WORDS``, or
    any failure while the store's disk has under ``FULL_DISK_FREE_BYTES`` free."""
    seen: set[int] = set()
    chain: BaseException | None = exc
    while chain is not None and id(chain) not in seen:
        seen.add(id(chain))
        if isinstance(chain, OSError) and chain.errno in (errno.ENOSPC, errno.EDQUOT):
            return store_write_error(root, chain)
        text = str(chain).lower()
        if any(w in text for w in _NO_SPACE_WORDS):
            return StoreError(f"the artifact store {root} is full (a stage could not write: {type(chain).__name__}: "
                              f"{' '.join(str(chain).split())[:200]}); free space or set KEPT_ARTIFACTS")
        chain = chain.__cause__ or chain.__context__
    try:
        free = shutil.disk_usage(root).free
    except OSError:
        return None
    if free < FULL_DISK_FREE_BYTES:
        return StoreError(f"the artifact store {root} is full ({free / 2**20:.1f} MiB free; a stage failed with "
                          f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}); free space or set KEPT_ARTIFACTS")
    return None


def store_write_error(root: Path, e: OSError) -> StoreError:
    """The StoreError for an OSError met while writing the store at ``root`` (full, not a folder, read-only)."""
    if e.errno == errno.ENOSPC or e.errno == errno.EDQUOT:
        return StoreError(f"the artifact store {root} is full ({e.strerror}); free space or set KEPT_ARTIFACTS")
    if e.errno in (errno.ENOTDIR, errno.EEXIST) and not root.is_dir():
        return StoreError(f"the artifact store {root} is not a folder; point KEPT_ARTIFACTS or store.root at a folder")
    if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return StoreError(
            f"the artifact store {root} is not writable ({e.strerror}: {e.filename}); "
            "point KEPT_ARTIFACTS or store.root at a writable folder"
        )
    return StoreError(f"cannot write to the artifact store {root}: {e}")
