"""``saaf space``: plots of a trained feature space (a command of the command kit)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from saaf.cli_kit import RunArg, add_command
from saaf.errors import SaafError


def space(run: RunArg, /, name: str = "autoencoder", out: Path | None = None) -> None:
    """Plot the feature space: ambiguity score per query with the threshold, and a 3-D code scatter.

    Args:
        run: Run folder with a trained and calibrated autoencoder.
        name: Autoencoder sub-folder to plot.
        out: Output folder for the PNGs (default RUN/<name>/plots).
    """
    from saaf.autoencoder.plots import plot_ambiguity, plot_codes
    from saaf.autoencoder.space import Space
    from saaf.autoencoder.train import label_pairs, load_inputs
    from saaf.pipeline import Run

    r = Run.open(run)
    sp = Space.load(r.require(name))
    inputs = load_inputs(r)
    out = Path(out) if out is not None else r.stage_dir(name) / "plots"
    texts, amb = _query_texts(r, inputs)
    feats = _text_feats(r, inputs.text_index, texts)
    p1 = plot_ambiguity(sp, texts, sp.encode(feats), amb, out / "ambiguity.png")
    img = inputs.image
    pairs = label_pairs(inputs.labels)
    owner: dict[str, int] = {}
    for t, tid, shared in pairs:
        owner[t] = -1 if shared else tid
    ltexts = sorted(owner)
    p2 = plot_codes(
        sp.encode(np.asarray(img["feats"], np.float32)),
        np.asarray(img["track_ids"]),
        sp.encode(np.stack([inputs.text_index[t] for t in ltexts])) if ltexts else np.zeros((0, sp.code_dim)),
        np.array([owner[t] for t in ltexts], np.int64),
        out / "codes.png",
        title=f"{sp.variant}, d={sp.code_dim}: image (dots) and label (crosses) codes",
    )
    typer.echo(f"wrote {p1} and {p2}")


def register(app: typer.Typer) -> None:
    add_command(app, "space", space)


def _query_texts(run, inputs) -> tuple[list[str], list[bool] | None]:
    """The scene's evaluation queries when it has queries.json, else the labels (shared = ambiguous)."""
    try:
        scene = run.scene()
        queries = scene.queries
    except SaafError:
        queries = []
    if queries:
        return [q.text for q in queries], [bool(q.ambiguous) for q in queries]
    from saaf.autoencoder.train import label_pairs

    amb: dict[str, bool] = {}
    for t, _, shared in label_pairs(inputs.labels):
        amb[t] = amb.get(t, False) or shared
    texts = sorted(amb)
    return texts, [amb[t] for t in texts]


def _text_feats(run, table: dict[str, np.ndarray], texts: list[str]) -> np.ndarray:
    """Text features ``[N, D]``: from features/text.npz, the rest encoded by the run's encoder."""
    missing = [t for t in texts if t not in table]
    if missing:
        from saaf.features import load_encoder_for

        enc = load_encoder_for(run)
        table = {**table, **dict(zip(missing, enc.encode_texts(missing), strict=True))}
    return np.stack([table[t] for t in texts]).astype(np.float32)
