"""Load a trained language field and answer text queries: ambiguity, candidates, masks and 3D boxes."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.calibration.decision import Decision, bank_inputs, calibrate_decision
from saaf.calibration.labels import LabelBank
from saaf.errors import SaafError
from saaf.features import read_text_features
from saaf.io import read_torch
from saaf.labels import labels_by_track, read_labels
from saaf.pipeline import Run
from saaf.query.boxes import default_voxel
from saaf.query.config import QueryConfig
from saaf.query.decide import Candidate, Decider
from saaf.query.locate import Locator
from saaf.query.render import FieldRender, SplatRGB


@dataclass
class QueryResult:
    """The answer to one query in one view.

    ambiguous: the decision: the verdict ``score > threshold``, overruled as ``reason`` says.
    score, threshold, scorer: the ambiguity score of the query, its threshold and the scorer's name, so
               that readers never score the query again: the calibrated Decision's verdict
               (saaf.calibration.decision). With QueryConfig.decision "fused" (default) and the query's
               text: the space's scorer fused with the label bank's witness (threshold 0, scorer
               "<space scorer>+labels"); otherwise the space's scorer alone (its calibrated threshold).
    reason:    why ``ambiguous`` is what it is: "scorer" (the score's verdict stands), "one candidate" (the
               scorer said ambiguous but the labels offer a single object: nothing to ask about),
               "surfaces" (every candidate is a background surface: answered with them), "instance"
               (closed-set retrieval of one track, never ambiguous).
    mask:      [H, W] bool at the scene's full resolution (pixels with cos(c, e_p) > tau for a retrieval
               code c); None without a view.
    gaussians: [M] int64 indices of the selected Gaussians (dominant cluster), empty when ambiguous.
    box:       [2, 3] world min / max corner, centroid [3] world; None when ambiguous or nothing matched.
    code:      [d] the query's code; ``retrieval_code`` [d] the code the mask and Gaussians were selected
               with: the target's prototype code for a specific answer about an object whose candidates
               came from the labels (QueryConfig.retrieve_with "target"), else the query's code;
               ``retrieval_codes`` [k, d] every code the mask and Gaussians are the union over (k > 1 only
               for a surface: the prototypes of the background tracks tied with the target on its best
               label, e.g. each wall; LabelBank.tied_surfaces).
    timings:   milliseconds per part: encode (text), compress (encoder of the space), score (ambiguity,
               candidates, per-pixel and per-Gaussian cosines), render (feature map; 0 when cached), locate.
    """

    text: str
    view: int | None
    ambiguous: bool
    norm: float
    score: float
    candidates: list[Candidate]
    mask: np.ndarray | None
    gaussians: np.ndarray
    box: np.ndarray | None
    centroid: np.ndarray | None
    code: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    track_id: int | None = None
    threshold: float = float("nan")
    scorer: str = ""
    reason: str = "scorer"
    retrieval_code: np.ndarray | None = None
    retrieval_codes: np.ndarray | None = None  # [k, d] the mask is the union over: k > 1 only for surfaces

    @property
    def scores(self) -> dict[int, float]:
        """Track id -> cos(q, its prototype) of the candidates (the result's ``scores``)."""
        return {c.track_id: c.score for c in self.candidates}

    @property
    def target(self) -> Candidate | None:
        """The retrieved instance for a specific query (the best candidate), None when ambiguous."""
        if self.ambiguous or not self.candidates:
            return None
        return self.candidates[0]

    def to_dict(self, mask: str = "rle") -> dict[str, Any]:
        """JSON-ready dict; ``mask`` is "rle" (run lengths, row-major, starting with a run of False) or
        "none"."""
        out: dict[str, Any] = {
            "text": self.text,
            "view": self.view,
            "ambiguous": bool(self.ambiguous),
            "norm": float(self.norm),
            "score": float(self.score),
            "threshold": float(self.threshold),
            "scorer": self.scorer,
            "reason": self.reason,
            "candidates": [
                {"track_id": c.track_id, "label": c.label, "score": round(float(c.score), 4)}
                for c in self.candidates
            ],
            "track_id": self.track_id,
            "num_gaussians": int(len(self.gaussians)),
            "box": None if self.box is None else np.round(self.box, 5).tolist(),
            "centroid": None if self.centroid is None else np.round(self.centroid, 5).tolist(),
            "timings_ms": {k: round(v, 3) for k, v in self.timings.items()},
        }
        if mask == "rle" and self.mask is not None:
            out["mask"] = mask_to_rle(self.mask)
        return out


# geometry_boxes per (run, tracks, depth source, voxel), in memory only: a few runs' worth (48 bytes a box).
_GEOMETRY_CACHE: dict[tuple, dict[int, np.ndarray]] = {}
_GEOMETRY_CACHE_SIZE = 8


def geometry_boxes(run: Run, scene: Any, voxel: float | None = None) -> dict[int, np.ndarray]:
    """{object track: [2, 3] world box} of ``run``'s tracks from their pixels back-projected with depth
    (saaf.query.boxes.track_boxes): the scene's depth maps, else depth rendered from the splat (as the
    tracker reads it, saaf.tracks.stage.depth_source). Computed once at load, held in memory, never
    written; {} for a run without tracks (every box then comes from the Gaussians). Background tracks
    (table, floor, walls) keep the Gaussians' box. ``voxel``: the clustering cell of the Gaussians
    (Locator.voxel), for the points' dominant cluster."""
    from saaf.query.boxes import track_boxes
    from saaf.tracks import TrackSet
    from saaf.tracks.stage import depth_source

    manifest = run.manifest("tracks")
    if manifest is None:
        return {}
    # Variants of one run loaded in one process (eval's ablation, benchmarks) share the boxes: the tracks'
    # digest, the depth source and the voxel name them; the splat's digest where depth is rendered.
    splat = None if scene.has_depth else (run.manifest("splat") or {}).get("digest")
    key = (str(run.path), manifest.get("digest"), bool(scene.has_depth), splat, voxel)
    if key in _GEOMETRY_CACHE:
        return {t: b.copy() for t, b in _GEOMETRY_CACHE[key].items()}
    tracks = TrackSet.load(run.stage_dir("tracks"))
    if not tracks.object_ids:
        return {}
    maps = {f: tracks.id_map(f).astype(np.uint16) for f in tracks.frames}  # as masks.npz holds them
    cameras = {f: scene.frames[f].camera for f in tracks.frames}
    depth = depth_source(run, scene)
    # The bottom goes to the support on measured depth only (saaf.query.boxes.SUPPORT_BAND says why).
    boxes = track_boxes(maps, cameras, depth, tracks.object_ids, voxel=voxel, support=scene.has_depth)
    while len(_GEOMETRY_CACHE) >= _GEOMETRY_CACHE_SIZE:
        _GEOMETRY_CACHE.pop(next(iter(_GEOMETRY_CACHE)))
    _GEOMETRY_CACHE[key] = boxes
    return {t: b.copy() for t, b in boxes.items()}


def mask_to_rle(mask: np.ndarray) -> dict[str, Any]:
    """Run-length encoding of an [H, W] bool mask: row-major, alternating runs starting with False."""
    flat = np.asarray(mask, bool).reshape(-1)
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0, *counts]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "order": "row-major", "counts": counts}


def rle_to_mask(rle: dict[str, Any]) -> np.ndarray:
    """Inverse of :func:`mask_to_rle`: [H, W] bool."""
    h, w = rle["size"]
    values = np.arange(len(rle["counts"])) % 2 == 1
    return np.repeat(values, rle["counts"]).reshape(h, w)


class LanguageField:
    """The query model of a trained run: a phrase in, its decision, candidates, mask, Gaussians and box out.

    It holds three parts: ``render`` (saaf.query.render.FieldRender: the field's feature maps), ``decide``
    (saaf.query.decide.Decider: the text's code, its candidates and the calibrated decision) and ``locate``
    (saaf.query.locate.Locator: masks, Gaussians, 3D box and centroid). Build it with
    :meth:`load` (or ``QueryConfig.setup(run)``): every threshold is read from the run's calibration, none
    computed; :meth:`assemble` builds one from parts in memory (tests, benchmarks).
    """

    def __init__(
        self, render: FieldRender, decide: Decider, locate: Locator, run_path: Path | None = None
    ) -> None:
        self.render = render
        self.decide = decide
        self.locate = locate
        self.run_path = run_path

    # ---- the parts' state, as readers (server, viewer, eval, dialogue) name it ---------------------------
    @property
    def config(self) -> QueryConfig:
        return self.decide.config

    @property
    def decision(self) -> Decision:
        """The calibrated ambiguity decision every query is decided by."""
        return self.decide.decision

    @property
    def scene(self) -> Any:
        return self.render.scene

    @property
    def gaussians(self) -> dict[str, torch.Tensor]:
        return self.render.gaussians

    @property
    def features(self) -> torch.Tensor:
        return self.render.features

    @property
    def space(self) -> Any:
        return self.decide.space

    @property
    def encoder(self) -> Any:
        return self.decide.encoder

    @property
    def labels(self) -> dict[int, list[dict[str, str]]]:
        return self.decide.labels

    @property
    def names(self) -> dict[int, str]:
        return self.decide.names

    @property
    def track_ids(self) -> np.ndarray:
        return self.decide.track_ids

    @property
    def prototypes(self) -> np.ndarray:
        return self.decide.prototypes

    @property
    def label_bank(self) -> LabelBank:
        return self.decide.bank

    @property
    def background_tracks(self) -> frozenset[int]:
        return self.decide.background

    @property
    def tau(self) -> float:
        """The retrieval threshold: the calibrated one (calibration.json), never a copy."""
        return self.locate.tau

    # ---- building -----------------------------------------------------------------------------------
    @classmethod
    def assemble(
        cls,
        scene: Any,
        gaussians: dict[str, torch.Tensor],
        features: torch.Tensor,
        space: Any,
        encoder: Any,
        labels: dict[int, list[dict[str, str]]],
        config: QueryConfig | None = None,
        decision: Decision | None = None,
        text_bank: dict[str, np.ndarray] | None = None,
        background_tracks: Any = (),
        rgb_renderer: Any = None,
        run_path: Path | None = None,
        track_boxes: dict[int, np.ndarray] | None = None,
    ) -> LanguageField:
        """A query model from parts in memory. Without ``decision`` the label bank and the decision are
        calibrated here, as the calibration stage does (saaf.calibration.decision.calibrate_decision);
        :meth:`load` always reads the stored one. ``track_boxes`` {track: [2, 3]} are the tracks' geometry
        boxes (:func:`geometry_boxes`); without them every box comes from the Gaussians."""
        config = config or QueryConfig()
        background = frozenset(int(t) for t in background_tracks)
        track_ids, texts_of, feats = bank_inputs(space, labels, dict(text_bank or {}), encoder.encode_texts)
        bank = LabelBank.build(track_ids, texts_of, feats, background=background)
        if decision is None:
            decision = Decision.of(space, config.decision, calibrate_decision(space, bank))
        bank.margin = decision.margin
        label_features = {t: np.stack([feats[x] for x in ts]) for t, ts in texts_of.items()}
        return cls(
            FieldRender(scene, gaussians, features, rgb_renderer, config.cache_size),
            Decider(space, encoder, labels, bank, decision, config, background, label_features),
            Locator.of(gaussians, features, decision.tau, config.box_sigmas, config.box, track_boxes),
            run_path,
        )

    @classmethod
    def load(cls, run: str | Path | Run, config: QueryConfig | None = None) -> LanguageField:
        """Load ``RUN/<field>/language.pt`` with the splat, the space ``RUN/<autoencoder>`` and its
        calibration (every threshold of the decision), the labels and the run's text encoder."""
        from saaf.autoencoder import Space
        from saaf.features import load_encoder_for
        from saaf.field.train import load_splat

        config = config or QueryConfig()
        run = run if isinstance(run, Run) else Run.open(run)
        state = read_torch(run.require(config.field) / "language.pt")
        gs = load_splat(run.require("splat"))
        feats = state["features"]
        if feats.shape[0] != gs["means"].shape[0]:
            raise SaafError(
                run.stage_dir(config.field) / "language.pt",
                f"has {feats.shape[0]} features for {gs['means'].shape[0]} Gaussians; re-run 'saaf field'",
            )
        cal = None if config.calibration is None else run.require(config.calibration)
        space = Space.load(run.require(config.autoencoder), calibration=cal)
        decision = Decision.of(space, config.decision)  # a calibration without the values is named now
        if feats.shape[1] != space.code_dim:
            raise SaafError(
                run.stage_dir(config.field) / "language.pt",
                f"features are {feats.shape[1]}-d but the space '{config.autoencoder}' has "
                f"{space.code_dim}-d codes",
            )
        text = read_text_features(run.require("features"))
        bank = {str(t): f.astype(np.float32) for t, f in zip(text["texts"], text["feats"], strict=True)}
        label_data = read_labels(run.require("labels"))
        background = [int(i["track_id"]) for i in label_data["instances"] if i.get("kind") == "background"]
        scene = run.scene()
        return cls.assemble(
            scene=scene,
            gaussians=gs,
            features=feats,
            space=space,
            encoder=load_encoder_for(run),
            labels=labels_by_track(label_data),
            config=config,
            decision=decision,
            text_bank=bank,
            background_tracks=background,
            rgb_renderer=SplatRGB(run.stage_dir("splat")),
            run_path=run.path,
            track_boxes=geometry_boxes(run, scene, default_voxel(gs["means"].numpy()))
            if config.box == "track"
            else None,
        )

    def with_config(self, config: QueryConfig, decision: Decision | None = None) -> LanguageField:
        """This query model under other query-time settings (decision rule, candidates, retrieval),
        sharing its render and locate parts and its calibrated values (benchmarks compare variants on one
        load); ``decision`` replaces the calibrated one (default: it, under ``config.decision``). The
        folders are the loaded ones: a config naming others is refused."""
        folders = ("field", "autoencoder", "calibration")
        if any(getattr(config, k) != getattr(self.config, k) for k in folders):
            raise SaafError("QueryConfig", "with_config keeps the loaded folders; load the other run parts")
        d = self.decide
        decision = decision or dataclasses.replace(d.decision, rule=config.decision)
        decide = Decider(
            d.space, d.encoder, d.labels, d.bank, decision, config, d.background, d.label_features
        )
        locate = self.locate
        if config.box_sigmas != locate.box_sigmas or config.box != locate.box:
            boxes = locate.track_boxes
            if config.box == "track" and not boxes and self.run_path is not None:
                boxes = geometry_boxes(Run.open(self.run_path), self.scene, locate.voxel)
            locate = dataclasses.replace(
                locate, box_sigmas=config.box_sigmas, box=config.box, track_boxes=boxes
            )
        return LanguageField(self.render, decide, locate, self.run_path)

    # ---- rendering ------------------------------------------------------------------------------------
    def render_view(self, view: int) -> tuple[np.ndarray, np.ndarray]:
        """Feature map of ``view`` at the scene's full resolution: ([H, W, d], alpha [H, W]), cached."""
        return self.render.render_view(view)

    def render_rgb(self, view: int) -> np.ndarray:
        """[H, W, 3] uint8 rendered colours of ``view``."""
        return self.render.render_rgb(view)

    def overlay(
        self, view: int, mask: np.ndarray | None, color: tuple[int, int, int] = (255, 0, 255)
    ) -> np.ndarray:
        """[H, W, 3] uint8 rendered view with ``mask`` tinted in ``color`` and the rest dimmed."""
        return self.render.overlay(view, mask, color)

    # ---- queries ---------------------------------------------------------------------------------------
    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """Text feature [D] and code [d] of ``text``, and the ms spent encoding and compressing it."""
        return self.decide.encode(text)

    def prototype(self, track_id: int) -> np.ndarray:
        """The prototype code [d] of the instance (track) ``track_id``."""
        return self.decide.prototype(track_id)

    def label_features(self, track_id: int) -> np.ndarray:
        """[L, D] text features of the labels of ``track_id`` (its name when it has none)."""
        return self.decide.label_features[int(track_id)]

    def candidates_for(self, q: np.ndarray, feature: np.ndarray | None = None) -> list[Candidate]:
        """Instances the query may mean, best first, at most ``max_candidates`` (Decider.candidates_for)."""
        return self.decide.candidates_for(q, feature)

    def query(self, text: str, view: int | None = None) -> QueryResult:
        """Answer ``text``: the calibrated decision, candidates, and for ``view`` the mask; for a specific
        query also the Gaussians, box and centroid of the target."""
        if not isinstance(text, str) or not text.strip():
            raise SaafError("query", "empty query text")
        feat, q, timings = self.encode(text.strip())
        return self.query_code(q, view, text=text.strip(), timings=timings, feature=feat)

    def query_instance(self, track_id: int, view: int | None = None) -> QueryResult:
        """Closed-set retrieval of one track: its prototype code is the query."""
        if int(track_id) not in self.track_ids:
            raise SaafError("track", f"no track {track_id}; tracks are {', '.join(map(str, self.track_ids))}")
        q = self.prototype(track_id)
        res = self.query_code(
            q, view, text=self.names[int(track_id)], force_specific=True, track_id=int(track_id)
        )
        res.track_id = int(track_id)
        res.reason = "instance"
        return res

    def query_code(
        self,
        q: np.ndarray,
        view: int | None,
        text: str = "",
        timings: dict[str, float] | None = None,
        force_specific: bool = False,
        feature: np.ndarray | None = None,
        track_id: int | None = None,
    ) -> QueryResult:
        """Score the code ``q`` [d] (of the text feature ``feature`` [D], when known): see :meth:`query`.
        ``force_specific`` skips the ambiguity test; ``track_id`` names the track the box is of (default:
        the answer's target)."""
        timings = dict(timings or {})
        if view is not None:
            self.render.check_view(view)
        t0 = time.perf_counter()
        j = self.decide.judge(q, feature, force_specific)
        t1 = time.perf_counter()
        mask = None
        render_ms = pixel_ms = 0.0
        if view is not None:
            fmap, _ = self.render_view(int(view))
            r1 = time.perf_counter()
            mask = self.locate.mask(fmap, j.retrieval_codes)
            render_ms, pixel_ms = (r1 - t1) * 1e3, (time.perf_counter() - r1) * 1e3
        t2 = time.perf_counter()
        if j.ambiguous:
            sel_idx, box, centroid = np.zeros(0, np.int64), None, None
        else:
            box_of = track_id if track_id is not None else None if j.target is None else j.target.track_id
            sel = self.locate.select(j.retrieval_codes, box_of)
            sel_idx, box, centroid = sel.indices, sel.box, sel.centroid
        t3 = time.perf_counter()
        timings.update(score=(t1 - t0) * 1e3 + pixel_ms, render=render_ms, locate=(t3 - t2) * 1e3)
        return QueryResult(
            text=text,
            view=None if view is None else int(view),
            ambiguous=j.ambiguous,
            norm=float(np.linalg.norm(q)),
            score=j.score,
            candidates=j.candidates,
            mask=mask,
            gaussians=sel_idx,
            box=box,
            centroid=centroid,
            code=q,
            timings=timings,
            track_id=None if j.target is None else j.target.track_id,
            threshold=j.threshold,
            scorer=j.scorer,
            reason=j.reason,
            retrieval_code=j.retrieval_codes[0],
            retrieval_codes=j.retrieval_codes,
        )
