"""Atomic artifact I/O: every file is written under a temporary name and renamed into place, so a
crash never leaves a half-written artifact behind, and readers that name the file they fail on."""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from saaf.errors import SaafError


def cache_root() -> Path:
    """saaf's cache folder (built extensions, fetched assets, WordNet, text embeddings, scenes):
    ``$SAAF_CACHE`` if set, else ``~/.cache/saaf``."""
    env = os.environ.get("SAAF_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "saaf"


def umask() -> int:
    """The process umask. Read from /proc where it can be (``os.umask`` can only be read by setting it,
    which would briefly give files other threads create the wrong mode)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def follow_umask(path: str | Path) -> None:
    """Give a file or folder made by ``tempfile`` (always 0600 / 0700) the mode an ordinary ``open`` or
    ``mkdir`` would have given it, so that artifacts are as readable as the user's other files."""
    path = Path(path)
    os.chmod(path, (0o777 if path.is_dir() else 0o666) & ~umask())


def make_temp_dir(parent: str | Path, prefix: str) -> Path:
    """A new empty folder in ``parent`` (to be renamed into place when complete), with umask modes."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    follow_umask(tmp)
    return tmp


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is renamed onto ``path``. The file gets
    the mode the umask gives new files (mkstemp alone would make every artifact 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.is_file():
            follow_umask(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def read_json(path: str | Path) -> Any:
    """Read JSON, turning a missing file or a syntax error into a SaafError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise SaafError(path, "file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise SaafError(path, f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except UnicodeDecodeError:
        raise SaafError(path, "not UTF-8 text") from None


def write_npz(path: str | Path, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes(path, buf.getvalue())


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise SaafError(path, "file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # numpy raises several types for a corrupt archive
        raise SaafError(path, f"unreadable npz archive ({e})") from None


def write_torch(path: str | Path, obj: Any) -> None:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes(path, buf.getvalue())


def read_torch(path: str | Path) -> Any:
    import torch

    path = Path(path)
    if not path.is_file():
        raise SaafError(path, "file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise SaafError(path, f"unreadable checkpoint ({e})") from None


def write_png(path: str | Path, array: np.ndarray) -> None:
    """Write uint8 (gray/RGB/RGBA) or uint16 (gray) arrays as PNG, atomically."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array)).save(buf, format="PNG")
    write_bytes(path, buf.getvalue())


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as an array (uint8 RGB/RGBA or uint16 gray), naming the file on failure."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise SaafError(path, "image file not found")
    try:
        with Image.open(path) as im:
            if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                return np.asarray(im).astype(np.uint16) if im.mode != "I" else np.asarray(im)
            if im.mode not in ("RGB", "RGBA", "L"):
                im = im.convert("RGBA" if "A" in im.mode else "RGB")
            return np.asarray(im)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as e:
        # SyntaxError/ValueError: PIL's answer to some garbled headers; a bomb claims billions of pixels
        raise SaafError(path, f"unreadable image ({e})") from None


def file_hash(path: str | Path, chunk: int = 1 << 20) -> str:
    """sha1 of a file's bytes (used by stage manifests to notice changed inputs)."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def config_hash(obj: Any) -> str:
    """Stable hash of a JSON-serialisable config."""
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=_json_default).encode()).hexdigest()
