"""One way to write a file atomically: JSON, text, bytes, torch checkpoints, images, EXRs.

Every writer goes through :func:`atomic_path`: the data is written to a temporary file in the
target's own folder (same file system, so ``os.replace`` is atomic), flushed to disk, given the
usual permissions, and moved over the target. On any failure (a full disk, an exception in the
writer, Ctrl-C) the temporary file is removed and the target keeps its previous content.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path


def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on failure it is
    removed. ``suffix`` keeps writers that choose their format by extension happy (``.png``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:  # the writer may have closed it: make its bytes durable
            os.fsync(f.fileno())
        os.chmod(tmp, _file_mode())  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def write_bytes_atomic(path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path, data, *, indent: int | None = 2, sort_keys: bool = True) -> Path:
    """JSON (``default=str`` for paths and the like) written atomically."""
    text = json.dumps(data, indent=indent, sort_keys=sort_keys, default=str)
    return write_text_atomic(path, text)


def torch_save_atomic(obj, path) -> Path:
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def save_image_atomic(path, image) -> Path:
    """An 8-bit RGB(A) or grey image (numpy, HxW[xC]) as PNG/JPEG by the target's extension (Pillow)."""
    import numpy as np
    from PIL import Image

    path = Path(path)
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    with atomic_path(path, suffix=path.suffix or ".png") as tmp:
        Image.fromarray(arr).save(tmp)
    return path
