"""PNG views of a feature space: ambiguity score per query with its threshold, and a 3-D scatter of codes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from saaf.autoencoder.space import Space
from saaf.io import write_bytes


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    write_bytes(path, buf.getvalue())


def pca3(codes: np.ndarray) -> np.ndarray:
    """``codes [N, d]`` -> ``[N, 3]``: the codes themselves when d <= 3 (zero-padded), else their
    projection on the first three principal axes (mean kept at the origin's image so norms stay readable)."""
    codes = np.asarray(codes, np.float64)
    if codes.shape[1] <= 3:
        return np.pad(codes, ((0, 0), (0, 3 - codes.shape[1])))
    _, _, vt = np.linalg.svd(codes - codes.mean(0), full_matrices=False)
    return codes @ vt[:3].T


def plot_ambiguity(
    space: Space, texts: list[str], codes: np.ndarray, ambiguous: list[bool] | None, path: str | Path
) -> Path:
    """Horizontal bars of the active scorer's score per text, coloured by the true ambiguity when known,
    with the calibrated threshold as a vertical line. ``codes [N, d]``."""
    plt = _figure()
    scores = space.ambiguity(codes)
    order = np.argsort(scores)
    h = max(3.0, 0.22 * len(texts) + 1.0)
    fig, ax = plt.subplots(figsize=(8, h))
    colors = ["tab:gray" if ambiguous is None else ("tab:red" if ambiguous[i] else "tab:blue") for i in order]
    ax.barh(np.arange(len(texts)), scores[order], color=colors)
    ax.set_yticks(np.arange(len(texts)), [texts[i] for i in order], fontsize=7)
    ax.axvline(space.threshold, color="k", ls="--", label=f"threshold {space.threshold:.3f}")
    ax.set_xlabel(f"ambiguity score ({space.scorer.name}; higher = more ambiguous)")
    title = f"{space.variant}, d={space.code_dim}"
    if ambiguous is not None:
        title += " — red: ambiguous, blue: specific (ground truth)"
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out


def plot_codes(
    image_codes: np.ndarray,
    image_ids: np.ndarray,
    text_codes: np.ndarray,
    text_ids: np.ndarray,
    path: str | Path,
    title: str = "",
) -> Path:
    """3-D scatter of image codes (dots) and text codes (crosses; id -1 = shared label, black) coloured by
    instance. ``*_codes [N, d]`` are projected together to three axes when d > 3."""
    plt = _figure()
    allc = pca3(np.concatenate([image_codes, text_codes], 0))
    pi, pt = allc[: len(image_codes)], allc[len(image_codes) :]
    cmap = plt.get_cmap("tab20")
    ids = sorted(set(np.asarray(image_ids).tolist()))
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for k, t in enumerate(ids):
        m = np.asarray(image_ids) == t
        ax.scatter(*pi[m].T, s=8, color=cmap(k % 20), label=f"track {t}")
        mt = np.asarray(text_ids) == t
        if mt.any():
            ax.scatter(*pt[mt].T, s=18, marker="x", color=cmap(k % 20))
    ms = np.asarray(text_ids) == -1
    if ms.any():
        ax.scatter(*pt[ms].T, s=18, marker="x", color="k", label="shared labels")
    ax.scatter([0], [0], [0], s=40, marker="+", color="k")
    ax.set_title(title or "codes (dots: image, crosses: text)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out
