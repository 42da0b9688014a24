"""Model checkpoints for the real backends (CLIP, SAM2): a local folder or a Hugging Face hub id, resolved to
one folder, checked for the right architecture before any weights load, and identified by content.

Checks run before a stage does any work, so that a wrong or missing model is one ``error:`` line: a path
that does not exist is called a missing folder (not a hub id), a checkpoint of another architecture is
named by its ``model_type``, and weights that would leave more than a few parameters randomly initialised
are refused (transformers only warns about them).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

from saaf.errors import SaafError
from saaf.io import file_hash, read_json

# Files that hold weights in a transformers checkpoint folder.
WEIGHT_SUFFIXES = (".safetensors", ".bin")
# Keys a checkpoint may lack or carry beyond the model: a couple of buffers differ between transformers
# versions; anything more means another architecture or a partial checkpoint.
KEY_TOLERANCE = 4
DTYPES = ("float32", "float16", "bfloat16")


@dataclass
class CheckpointConfig:
    """Which transformers checkpoint a backend loads and where it runs: the settings every model-backed
    backend shares (``ClipConfig`` and ``Sam2Config`` extend it, each with its own default ``model``).

    Attributes:
        model: hub id (downloaded unless HF_HUB_OFFLINE is set) or local folder of a transformers
            checkpoint.
        revision: hub revision (branch, tag or commit) of ``model``; ignored for a local folder.
        device: torch device ("cpu", "cuda", "cuda:1", "mps").
        dtype: weights and activations: "float32", "float16" or "bfloat16" (half precision pays on CUDA
            only).
    """

    option: ClassVar[str] = "model"  # the option group errors name ("clip", "sam2")

    model: str = ""
    revision: str | None = None
    device: str = "cpu"
    dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise SaafError(
                f"--{self.option}.dtype", f"unknown dtype '{self.dtype}'; choose one of {', '.join(DTYPES)}"
            )
        if not str(self.model).strip():
            raise SaafError(f"--{self.option}.model", "is empty: give a hub id or a local folder")


@dataclass(frozen=True)
class Checkpoint:
    """A resolved checkpoint: the folder its files are in and what identifies it.

    source:    what the user gave (hub id or folder).
    folder:    the local folder with config.json and the weights.
    revision:  the hub revision asked for (None for a local folder or the default branch).
    commit:    the hub commit the files came from (None for a local folder).
    sha1:      content hash of config.json and the weight files (local folders; hub files are identified
               by their commit).
    model_type: config.json's model_type.
    """

    source: str
    folder: Path
    revision: str | None
    commit: str | None
    sha1: str | None
    model_type: str

    def provenance(self) -> dict[str, Any]:
        """What a stage records so that other weights under the same name rerun it: every field but the
        local folder (which differs between machines), ``source`` recorded as ``model``."""
        identity = {k: v for k, v in asdict(self).items() if k != "folder"}
        return {"model": identity.pop("source"), **identity}


def _looks_local(source: str) -> bool:
    """A path rather than a hub id (``org/name``): absolute, relative with ./ or ../, home, or deeper."""
    return source.startswith(("/", "./", "../", "~", ".\\")) or source.count("/") > 1


def resolve(source: str, revision: str | None, option: str, what: str) -> Checkpoint:
    """The checkpoint folder of ``source`` (downloaded from the hub unless ``HF_HUB_OFFLINE`` is set).

    ``option`` names the setting the user gave it with (errors say it); ``what`` names the model kind.
    """
    source = str(source)
    local = Path(source).expanduser()
    if local.is_dir():
        folder, commit = local.resolve(), None
    elif local.exists():
        raise SaafError(source, f"{option}: is a file; give the folder of a transformers {what} checkpoint")
    elif _looks_local(source):
        raise SaafError(source, f"{option}: local folder not found (give an existing folder or a hub id)")
    else:
        folder, commit = _download(source, revision, option, what)
    if not (folder / "config.json").is_file():
        raise SaafError(
            folder, f"{option}: no config.json: not a transformers checkpoint folder ({what} expected)"
        )
    weights = sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and p.name.endswith(WEIGHT_SUFFIXES) and "open_clip" not in p.name
    )
    if not weights:
        raise SaafError(folder, f"{option}: no weight files (*.safetensors or *.bin) in the {what} folder")
    config = read_json(folder / "config.json")
    model_type = str(config.get("model_type", "")) if isinstance(config, dict) else ""
    sha1 = None
    if commit is None:
        sha1 = _folder_hash([folder / "config.json", *weights])
    return Checkpoint(source, folder, revision if commit is not None else None, commit, sha1, model_type)


_HASHES: dict[tuple[str, int, int], str] = {}


def _folder_hash(files: list[Path]) -> str:
    """sha1 over the files' hashes (cached per path, size and mtime: weights are hundreds of MB)."""
    import hashlib

    h = hashlib.sha1()
    for p in files:
        st = p.stat()
        key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
        if key not in _HASHES:
            _HASHES[key] = file_hash(p)
        h.update(f"{p.name}:{_HASHES[key]}\n".encode())
    return h.hexdigest()


def _download(repo: str, revision: str | None, option: str, what: str) -> tuple[Path, str | None]:
    try:
        from huggingface_hub import snapshot_download
        from huggingface_hub.errors import (
            GatedRepoError,
            HFValidationError,
            LocalEntryNotFoundError,
            RepositoryNotFoundError,
            RevisionNotFoundError,
        )
    except ImportError as e:
        raise SaafError("huggingface_hub", f"not importable ({e}); it comes with transformers") from None
    # Configs, tokenizer files and transformers weights only (repos often carry the same weights for
    # other frameworks too); .bin weights only where no safetensors exist.
    patterns = ["*.json", "*.txt", "model*.safetensors"]
    try:
        path = Path(snapshot_download(repo, revision=revision, allow_patterns=patterns))
        if not any(path.glob("model*.safetensors")):
            path = Path(snapshot_download(repo, revision=revision, allow_patterns=["pytorch_model*.bin"]))
    except HFValidationError:
        raise SaafError(
            repo,
            f"{option}: neither an existing local folder nor a valid hub id (hub ids look like org/name)",
        ) from None
    except GatedRepoError:
        raise SaafError(repo, f"{option}: gated on the hub: accept its licence and set HF_TOKEN") from None
    except RepositoryNotFoundError:
        raise SaafError(
            repo, f"{option}: no such model on the hub (nor a local folder of that name) - check the id"
        ) from None
    except RevisionNotFoundError:
        raise SaafError(repo, f"{option}: the hub has no revision '{revision}' of it") from None
    except LocalEntryNotFoundError:
        offline = os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0", "false", "False")
        why = "HF_HUB_OFFLINE is set" if offline else "the hub cannot be reached"
        raise SaafError(
            repo, f"{option}: not in the local hub cache and {why}; download it first or give a local folder"
        ) from None
    except OSError as e:
        raise SaafError(repo, f"{option}: download failed ({str(e).splitlines()[0][:160]})") from None
    commit = path.name if path.parent.name == "snapshots" else None
    return path, commit


def require_model_type(
    ckpt: Checkpoint, allowed: tuple[str, ...], option: str, what: str, hint: str = ""
) -> None:
    """Refuse a checkpoint whose config.json names another architecture."""
    if ckpt.model_type not in allowed:
        kind = f"model_type '{ckpt.model_type}'" if ckpt.model_type else "no model_type"
        raise SaafError(
            ckpt.source,
            f"{option}: this checkpoint has {kind}, not a {what} checkpoint ({' or '.join(allowed)})"
            + (f"; {hint}" if hint else ""),
        )


def check_device(device: str, option: str) -> None:
    """Refuse a torch device that this machine or torch build does not have."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise SaafError(device, f"{option}: not a torch device (cpu, cuda, cuda:1, mps)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
            raise SaafError(
                device,
                f"{option}: CUDA is not available (torch {torch.__version__}, {build}); use cpu, or install "
                "torch with CUDA (docs/REAL_MODELS.md)",
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise SaafError(device, f"{option}: only {torch.cuda.device_count()} CUDA device(s) here")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise SaafError(device, f"{option}: MPS is not available on this machine")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise SaafError(device, f"{option}: unsupported device type '{dev.type}' (cpu, cuda, mps)")


def torch_dtype(dtype: str, option: str):
    """The torch dtype named by one of DTYPES."""
    import torch

    if dtype not in DTYPES:
        raise SaafError(dtype, f"{option}: unknown dtype; choose one of {', '.join(DTYPES)}")
    return getattr(torch, dtype)


def load_model(cls, ckpt: Checkpoint, option: str, what: str, dtype: str = "float32", **kwargs):
    """``cls.from_pretrained`` on the resolved folder, refusing weights that leave more than KEY_TOLERANCE
    parameters missing (randomly initialised) or unused."""
    import logging

    import transformers

    # transformers prints a table of every missing key and a progress bar per load; the error below says
    # what matters in one line (a fit's stderr stays one `error:` line).
    verbosity = transformers.logging.get_verbosity()
    bars = transformers.logging.is_progress_bar_enabled()
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    logging.getLogger("transformers").setLevel(logging.ERROR)
    try:
        model, info = cls.from_pretrained(
            ckpt.folder, dtype=torch_dtype(dtype, option), output_loading_info=True, **kwargs
        )
    except (OSError, ValueError, RuntimeError, KeyError, TypeError) as e:
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise SaafError(ckpt.folder, f"{option}: cannot load it as {what} ({first})") from None
    finally:
        transformers.logging.set_verbosity(verbosity)
        if bars:
            transformers.logging.enable_progress_bar()
    missing = sorted(info.get("missing_keys") or [])
    unexpected = sorted(info.get("unexpected_keys") or [])
    mismatched = [str(m[0]) if isinstance(m, tuple) else str(m) for m in info.get("mismatched_keys") or []]
    if len(missing) > KEY_TOLERANCE or len(unexpected) > KEY_TOLERANCE or mismatched:
        example = (missing or mismatched or unexpected)[:3]
        raise SaafError(
            ckpt.source,
            f"{option}: {len(missing)} missing, {len(unexpected)} unexpected and {len(mismatched)} "
            f"mismatched weights for {what} (e.g. {', '.join(example)}): the checkpoint does not hold this "
            "model (its parameters would be random)",
        )
    return model
