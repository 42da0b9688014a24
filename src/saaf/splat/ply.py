"""The standard 3DGS PLY layout (what the INRIA code writes and splat viewers read), via plyfile.

Per vertex: x y z, nx ny nz (zeros), f_dc_0..2, f_rest_0..(3K-1) (channel-major: all K coefficients of
red, then green, then blue), opacity (logit), scale_0..2 (log), rot_0..3 (wxyz, unnormalised).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from saaf.errors import SaafError
from saaf.io import atomic_path


def write_ply(
    path: str | Path,
    means: np.ndarray,
    quats: np.ndarray,
    log_scales: np.ndarray,
    logit_opacities: np.ndarray,
    sh0: np.ndarray,
    shN: np.ndarray,
) -> None:
    """Write raw (unactivated) parameters: means [N,3], quats [N,4], log scales [N,3], logits [N],
    sh0 [N,1,3], shN [N,K,3] (K may be 0)."""
    n = len(means)
    K = shN.shape[1] if shN.ndim == 3 else 0
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * K)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    rest = shN.transpose(0, 2, 1).reshape(n, 3 * K) if K else np.zeros((n, 0), np.float32)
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
    vertex = np.empty(n, dtype=[(k, "f4") for k in names])
    for i, k in enumerate(names):
        vertex[k] = data[:, i]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp))


def read_ply(path: str | Path) -> dict[str, np.ndarray | int]:
    """Read a 3DGS PLY into raw arrays (keys as :func:`write_ply`'s arguments, plus ``sh_degree``)."""
    path = Path(path)
    if not path.is_file():
        raise SaafError(path, "file not found")
    try:
        v = PlyData.read(str(path))["vertex"]
    except Exception as e:  # plyfile raises several types for a malformed file
        raise SaafError(path, f"not a readable PLY file ({e})") from None
    names = {p.name for p in v.properties}
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2"]
    need += [f"rot_{i}" for i in range(4)]
    missing = [k for k in need if k not in names]
    if missing:
        raise SaafError(path, f"not a 3D Gaussian splatting PLY: missing {', '.join(missing)}")
    col = lambda *ks: np.stack([np.asarray(v[k], np.float32) for k in ks], axis=1)  # noqa: E731
    n_rest = len([k for k in names if k.startswith("f_rest_")])
    if n_rest % 3:
        raise SaafError(path, f"{n_rest} f_rest properties is not a multiple of 3")
    K = n_rest // 3
    degree = math.isqrt(K + 1) - 1
    if (degree + 1) ** 2 != K + 1:
        raise SaafError(path, f"{K + 1} SH coefficients per channel is not a square")
    rest = col(*[f"f_rest_{i}" for i in range(n_rest)]) if K else np.zeros((len(v), 0), np.float32)
    return {
        "means": col("x", "y", "z"),
        "quats": col("rot_0", "rot_1", "rot_2", "rot_3"),
        "log_scales": col("scale_0", "scale_1", "scale_2"),
        "logit_opacities": np.asarray(v["opacity"], np.float32),
        "sh0": col("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :],
        "shN": rest.reshape(len(v), 3, K).transpose(0, 2, 1).copy(),
        "sh_degree": degree,
    }
