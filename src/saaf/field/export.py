"""``saaf export RUN``: the language field as a 3DGS PLY that other viewers can colour by.

The file holds the splat's standard 3DGS properties (``saaf.splat.ply``: any splat viewer opens it) and,
per Gaussian, ``instance`` (the track id whose prototype its code is nearest to, -1 when no prototype
reaches the calibrated retrieval threshold tau or the Gaussian has no code), ``label_index`` (the row of
that instance's most specific label in the label table, -1 for none) and its code ``lang_0..lang_{d-1}``.
The label table is in the header (``comment saaf label K TEXT``) and in a side file ``FILE.labels.json``
with the instances. ``--colour instance`` replaces the colours by one colour per instance (grey for
none), so a plain splat viewer shows the segmentation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import tyro

from saaf.cli_kit import RunArg, add_command
from saaf.errors import SaafError
from saaf.io import read_torch, write_json
from saaf.pipeline import Run

LEVELS = ("specific", "attribute", "category", "supercategory")  # most specific first
NONE_GREY = 0.5


def most_specific(labels: list[dict[str, str]]) -> str | None:
    """The text of the most specific of a track's labels (its first at that level), None for none."""
    rank = {lv: k for k, lv in enumerate(LEVELS)}
    ranked = sorted(enumerate(labels), key=lambda kl: (rank.get(kl[1].get("level"), len(LEVELS)), kl[0]))
    return ranked[0][1]["text"] if ranked else None


def nearest_instances(
    codes: np.ndarray, prototypes: np.ndarray, track_ids: np.ndarray, tau: float
) -> np.ndarray:
    """Per code [N, d], the track id of the prototype [T, d] with the highest cosine, -1 where that
    cosine is below ``tau`` or the code is zero."""
    if len(track_ids) == 0:
        return np.full(len(codes), -1, np.int64)
    norms = np.linalg.norm(codes, axis=1)
    pn = prototypes / np.maximum(np.linalg.norm(prototypes, axis=1, keepdims=True), 1e-12)
    cos = (codes / np.maximum(norms, 1e-12)[:, None]) @ pn.T
    best = cos.argmax(1)
    ok = (norms > 1e-12) & (cos[np.arange(len(codes)), best] >= tau)
    return np.where(ok, np.asarray(track_ids, np.int64)[best], -1)


def instance_colours(track_ids: list[int]) -> dict[int, np.ndarray]:
    """A distinct, saturated RGB in [0, 1] per track id (golden-ratio hues, fixed by the id's rank)."""
    import colorsys

    return {
        t: np.round(colorsys.hsv_to_rgb((0.618034 * k) % 1.0, 0.85, 0.95), 4)  # as the table lists them
        for k, t in enumerate(sorted(track_ids))
    }


def export_field(
    run: Run | str | Path, out: str | Path | None = None, colour: str = "sh", field: str = "field"
) -> dict[str, Any]:
    """Write the language field of ``run`` (stage folder ``field``) as a PLY (default
    ``RUN/export/language.ply``, ``language_instance.ply`` with ``colour="instance"``) and its label table
    beside it (``<name>.labels.json``); returns the table's content with the paths."""
    from saaf.autoencoder import Space
    from saaf.autoencoder.calibrate import calibration_stage
    from saaf.labels.base import labels_by_track, read_labels
    from saaf.splat.gaussians import Gaussians
    from saaf.splat.ply import write_ply
    from saaf.splat.sh import rgb_to_sh0

    if colour not in ("sh", "instance"):
        raise SaafError("--colour", f"must be sh or instance, got {colour!r}")
    run = run if isinstance(run, Run) else Run.open(run)
    field_dir = run.require(field)
    state = read_torch(field_dir / "language.pt")
    if not isinstance(state, dict) or "features" not in state:
        raise SaafError(field_dir / "language.pt", "not a language field (no features)")
    g = Gaussians.load(run.require("splat"))
    feats = state["features"].float().numpy()
    if feats.shape[0] != len(g):
        raise SaafError(
            field_dir / "language.pt",
            f"has {feats.shape[0]} features for {len(g)} Gaussians; rerun 'saaf field'",
        )
    ae = str(state.get("autoencoder", "autoencoder"))
    space = Space.load(run.require(ae), calibration=run.require(calibration_stage(ae)))
    track_ids = np.asarray(space.prototypes.track_ids, np.int64)
    instance = nearest_instances(feats, np.asarray(space.reference_codes, np.float32), track_ids, space.tau)

    data = read_labels(run.require("labels"))
    by_track = labels_by_track(data)
    kinds = {int(i["track_id"]): i.get("kind", "object") for i in data["instances"]}
    texts: list[str] = []
    label_of: dict[int, int] = {}
    for t in (int(t) for t in track_ids):
        text = most_specific(by_track.get(t, []))
        if text is not None:
            text = " ".join(text.split())  # one header line each
            if text not in texts:
                texts.append(text)
            label_of[t] = texts.index(text)
    label_index = np.array([label_of.get(int(t), -1) for t in instance], np.int64)

    sh0, shN = g.sh0.numpy(), g.shN.numpy()
    if colour == "instance":
        palette = instance_colours([int(t) for t in track_ids])
        rgb = np.full((len(g), 3), NONE_GREY)
        for t, c in palette.items():
            rgb[instance == t] = c
        sh0 = rgb_to_sh0(torch.as_tensor(rgb, dtype=torch.float32)).numpy()[:, None, :]
        shN = np.zeros_like(shN)
    default = "language_instance.ply" if colour == "instance" else "language.ply"
    out = Path(out) if out is not None else run.path / "export" / default
    if out.suffix != ".ply":
        raise SaafError("--out", f"must name a .ply file, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    extra = {"instance": instance, "label_index": label_index}
    extra.update({f"lang_{k}": feats[:, k] for k in range(feats.shape[1])})
    comments = [f"saaf label {k} {text}" for k, text in enumerate(texts)]
    comments += [f"saaf code_dim {feats.shape[1]}", f"saaf colour {colour}"]
    c = g.to_checkpoint()
    write_ply(out, c["means"].numpy(), c["quats"].numpy(), c["scales"].numpy(), c["opacities"].numpy(),
              sh0, shN, background=g.background, extra=extra, comments=comments)  # fmt: skip
    table = {
        "ply": str(out),
        "labels": texts,
        "instances": [
            {
                "track_id": int(t),
                "kind": kinds.get(int(t), "object"),
                "label": None if int(t) not in label_of else texts[label_of[int(t)]],
                "label_index": label_of.get(int(t), -1),
                "gaussians": int((instance == t).sum()),
                **({"rgb": [float(x) for x in palette[int(t)]]} if colour == "instance" else {}),
            }
            for t in track_ids
        ],
        "unassigned": int((instance < 0).sum()),
        "code_dim": int(feats.shape[1]),
        "tau": float(space.tau),
        "colour": colour,
    }
    side = out.with_suffix(".labels.json")
    write_json(side, table)
    table["labels_json"] = str(side)
    return table


def export(
    run: RunArg,
    /,
    out: Annotated[Path | None, tyro.conf.arg(aliases=("-o",))] = None,
    colour: Literal["sh", "instance"] = "sh",
    field: str = "field",
) -> None:
    """Write the language field as a 3DGS PLY other viewers can colour by: the splat's properties plus
    per-Gaussian instance (track id, -1 for none), label_index and the code lang_0..lang_{d-1}.

    Args:
        run: Run folder with a trained field.
        out: The PLY to write (default RUN/export/language.ply, or language_instance.ply with --colour
            instance); its label table goes beside it as NAME.labels.json.
        colour: "sh": the splat's own colours; "instance": one colour per instance (grey for none), so a
            plain splat viewer shows the segmentation.
        field: The field stage folder to export (field_<x> for a variant).
    """
    import typer

    t = export_field(run, out, colour, field)
    n = sum(i["gaussians"] for i in t["instances"]) + t["unassigned"]
    typer.echo(
        f"export: {n} Gaussians, {len(t['instances'])} instances ({t['unassigned']} Gaussians none), "
        f"{len(t['labels'])} labels, {t['code_dim']}-d codes -> {t['ply']} (+ {t['labels_json']})"
    )


def register(app: Any) -> None:
    add_command(app, "export", export)
