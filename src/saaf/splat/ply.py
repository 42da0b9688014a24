"""The standard 3DGS PLY layout (what the INRIA code writes and splat viewers read), via plyfile.

Per vertex: x y z, nx ny nz (zeros), f_dc_0..2, f_rest_0..44 (channel-major: all 15 coefficients of
red, then green, then blue; zeros beyond the fitted degree, since the reference loader expects exactly 45),
opacity (logit), scale_0..2 (log), rot_0..3 (wxyz, unnormalised). Two header comments carry what the
layout has no column for: ``saaf sh_degree D`` (the fitted degree, so that reading back gives the same
Gaussians) and ``saaf background R G B`` (the colour fitted behind them: without it a loaded splat renders
on black).

Reading accepts what other tools write: extra or reordered columns (uchar colours, normals, ...), any
numeric type, either byte order, and fewer f_rest (a lower degree).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from plyfile import PlyData, PlyElement

from saaf.errors import SaafError
from saaf.io import atomic_path

MAX_DEGREE = 3
REST_PER_CHANNEL = (MAX_DEGREE + 1) ** 2 - 1  # 15: the reference loader's 45 f_rest


def write_ply(
    path: str | Path,
    means: np.ndarray,
    quats: np.ndarray,
    log_scales: np.ndarray,
    logit_opacities: np.ndarray,
    sh0: np.ndarray,
    shN: np.ndarray,
    background: tuple[float, float, float] | None = None,
    extra: Mapping[str, np.ndarray] | None = None,
    comments: Sequence[str] = (),
) -> None:
    """Write raw (unactivated) parameters: means [N,3], quats [N,4], log scales [N,3], logits [N],
    sh0 [N,1,3], shN [N,K,3] (K = 0, 3, 8 or 15), and the background colour as a header comment.

    ``extra`` adds per-vertex columns after the standard ones (integer arrays as int32, others float32:
    ``saaf export``'s instance, label_index and lang_*), which readers of the layout ignore; ``comments``
    adds header lines (one line each)."""
    n = len(means)
    K = shN.shape[1] if shN.ndim == 3 else 0
    degree = math.isqrt(K + 1) - 1
    if K > REST_PER_CHANNEL or (degree + 1) ** 2 != K + 1:
        raise SaafError(path, f"{K} higher-order SH coefficients is no SH degree 0..{MAX_DEGREE}")
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * REST_PER_CHANNEL)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    full = np.zeros((n, REST_PER_CHANNEL, 3), np.float32)
    if K:
        full[:, :K] = shN
    rest = full.transpose(0, 2, 1).reshape(n, 3 * REST_PER_CHANNEL)
    cols = [
        means,
        np.zeros((n, 3)),
        sh0.reshape(n, 3),
        rest,
        logit_opacities.reshape(n, 1),
        log_scales,
        quats,
    ]
    data = np.concatenate([np.asarray(c, np.float32) for c in cols], axis=1)
    extra = dict(extra or {})
    clash = [k for k in extra if k in names]
    bad = [k for k, a in extra.items() if np.shape(a) != (n,)]
    if clash or bad:
        raise SaafError(path, f"extra columns must be new names of shape [{n}], got {clash + bad}")
    kinds = {k: "i4" if np.issubdtype(np.asarray(a).dtype, np.integer) else "f4" for k, a in extra.items()}
    vertex = np.empty(n, dtype=[(k, "f4") for k in names] + list(kinds.items()))
    for i, k in enumerate(names):
        vertex[k] = data[:, i]
    for k, a in extra.items():
        vertex[k] = np.asarray(a).astype(kinds[k])
    header = [f"saaf sh_degree {degree}"]
    if background is not None:
        header.append("saaf background " + " ".join(repr(float(c)) for c in background))
    for c in comments:
        if "\n" in c or "\r" in c:
            raise SaafError(path, f"a PLY header comment is one line, got {c!r}")
        header.append(c)
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], comments=header).write(str(tmp))


def _comment(ply: PlyData, key: str) -> list[str] | None:
    for c in ply.comments:
        parts = c.split()
        if len(parts) >= 2 and parts[0] == "saaf" and parts[1] == key:
            return parts[2:]
    return None


def read_ply(path: str | Path) -> dict[str, Any]:
    """Read a 3DGS PLY into raw arrays (keys as :func:`write_ply`'s arguments, plus ``sh_degree``;
    ``background`` is None when the file has no saaf comment)."""
    path = Path(path)
    if not path.is_file():
        raise SaafError(path, "file not found")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        data = v.data
    except Exception as e:  # plyfile raises several types for a malformed or truncated file
        raise SaafError(path, f"not a readable PLY file ({type(e).__name__}: {e})") from None
    names = {p.name for p in v.properties}
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2"]
    need += [f"rot_{i}" for i in range(4)]
    missing = [k for k in need if k not in names]
    if missing:
        raise SaafError(path, f"not a 3D Gaussian splatting PLY: missing {', '.join(missing)}")

    def col(*ks: str) -> np.ndarray:
        # Copied out of the record array: with a uchar (or any odd-sized) column, a field view is
        # strided and unaligned, which torch.from_numpy refuses; other byte orders become native.
        return np.ascontiguousarray(np.stack([np.asarray(data[k], np.float32) for k in ks], axis=1))

    n = len(data)
    n_rest = len([k for k in names if k.startswith("f_rest_")])
    rest_names = [f"f_rest_{i}" for i in range(n_rest)]
    if n_rest % 3 or not set(rest_names) <= names:
        raise SaafError(path, f"f_rest properties must be f_rest_0..f_rest_<3K-1>, got {n_rest}")
    K = n_rest // 3
    degree = math.isqrt(K + 1) - 1
    if (degree + 1) ** 2 != K + 1 or degree > MAX_DEGREE:
        raise SaafError(path, f"{K + 1} SH coefficients per channel is not (degree + 1)^2, degree <= 3")
    rest = col(*rest_names) if K else np.zeros((n, 0), np.float32)
    shN = rest.reshape(n, 3, K).transpose(0, 2, 1).copy()
    stated = _comment(ply, "sh_degree")
    if stated is not None:
        try:
            d = int(stated[0])
        except (ValueError, IndexError):
            raise SaafError(path, f"bad 'saaf sh_degree' comment: {' '.join(stated)!r}") from None
        k = (d + 1) ** 2 - 1
        if not 0 <= d <= degree:
            raise SaafError(path, f"'saaf sh_degree {d}' but the file holds degree {degree}")
        if not np.any(shN[:, k:]):  # the padding saaf writes; anything else is kept
            shN, degree = np.ascontiguousarray(shN[:, :k]), d
    background = None
    bg = _comment(ply, "background")
    if bg is not None:
        try:
            background = tuple(float(x) for x in bg)
        except ValueError:
            background = ()
        if len(background) != 3 or not all(math.isfinite(c) for c in background):
            raise SaafError(path, f"bad 'saaf background' comment: {' '.join(bg)!r}")
    return {
        "means": col("x", "y", "z"),
        "quats": col("rot_0", "rot_1", "rot_2", "rot_3"),
        "log_scales": col("scale_0", "scale_1", "scale_2"),
        "logit_opacities": np.ascontiguousarray(np.asarray(data["opacity"], np.float32)),
        "sh0": col("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :],
        "shN": shN,
        "sh_degree": degree,
        "background": background,
    }
