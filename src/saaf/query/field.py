"""Load a trained language field and answer text queries: ambiguity, candidates, masks and 3D boxes."""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from saaf.errors import SaafError
from saaf.features import read_text_features
from saaf.io import read_torch
from saaf.labels import LEVELS, labels_by_track, read_labels
from saaf.pipeline import Run
from saaf.query.ambiguity import DECISIONS, CodeWitness, fused_score
from saaf.query.boxes import cosine_to, default_voxel, locate_union
from saaf.query.candidates import LabelBank


@dataclass
class Candidate:
    """An instance a query may mean: its track id, its most specific label, and its score (the best cosine
    of the query to one of its labels, or cos(q, its prototype) when scored by codes)."""

    track_id: int
    label: str
    score: float


@dataclass
class QueryResult:
    """The answer to one query in one view.

    ambiguous: the decision: the verdict ``score > threshold``, overruled as ``reason`` says.
    score, threshold, scorer: the ambiguity score of the query, its threshold and the scorer's name, so
               that readers never score the query again. With ``LanguageField.decision="fused"`` (default)
               and the query's text: the space's scorer fused with the label bank's witness
               (saaf.query.ambiguity; threshold 0, scorer "<space scorer>+labels"); otherwise the space's
               scorer alone (saaf.autoencoder.Space.decide: its score and calibrated threshold).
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
               came from the labels (``LanguageField.retrieve_with="target"``), else the query's code;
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


RETRIEVE_WITH = ("target", "query")
# A specific answer about a background surface is the union over: "tied", the background tracks tied with
# the target on its best label (LabelBank.tied_surfaces); "candidates", every candidate when all are
# surfaces (the rule before, which also took the table and floor within the margin of "the walls").
SURFACES = ("tied", "candidates")


class LanguageField:
    """A trained language field with everything a query needs: the frozen Gaussians and their features, the
    feature space (encoder, prototypes, ambiguity scorer, tau), the text encoder and the track labels.

    Build it with :meth:`load`; the constructor takes the parts so that tests can hand in their own.
    Thresholds are the space's, decided once at calibration (``space.decide``, ``space.tau``).

    ``retrieve_with`` "target" (default) selects a specific answer's pixels and Gaussians with the code of
    the instance the query's labels point at (its prototype) when that is an object; "query" with the
    query's own code, as the paper does. Measured on the scene suite's held-out paraphrases (fast preset,
    12 background-as-0 scenes): a paraphrase's code often sits between two instances or below tau (the
    text encoder places "the cup in fire-engine red" 0.54 from the red mug's prototype), while the label
    bank names the right instance for 101 of 106 specific paraphrases vs 95 of 106 for the code's nearest
    prototype; benchmarks/suite_bench.py has the mIoU before and after. ``ask_one`` True keeps the
    scorer's verdict when the labels offer a single object (the paper's test alone); by default such a
    query is answered with that object. ``decision`` "fused" (default) decides ambiguity with the space's
    scorer and the label bank's witness together (saaf.query.ambiguity says why); "scorer" with the space's
    scorer alone, the paper's test. ``surfaces`` "tied" (default) answers a specific query about a
    background surface with every background track tied with the target on its best label (one wall per
    track, each labelled alike), "candidates" with every candidate when all are surfaces (the rule before).
    """

    def __init__(
        self,
        scene: Any,
        gaussians: dict[str, torch.Tensor],
        features: torch.Tensor,
        space: Any,
        encoder: Any,
        labels: dict[int, list[dict[str, str]]],
        run_path: Path | None = None,
        rgb_renderer: Any = None,
        cache_size: int = 32,
        max_candidates: int = 5,
        candidate_ratio: float = 0.5,
        text_bank: dict[str, np.ndarray] | None = None,
        candidate_source: str = "labels",
        background_tracks: Iterable[int] = (),
        retrieve_with: str = "target",
        ask_one: bool = False,
        decision: str = "fused",
        surfaces: str = "tied",
    ) -> None:
        if candidate_source not in ("labels", "codes"):
            raise SaafError("candidate_source", f"{candidate_source!r}: choose 'labels' or 'codes'")
        if retrieve_with not in RETRIEVE_WITH:
            raise SaafError("retrieve_with", f"{retrieve_with!r}: choose one of {', '.join(RETRIEVE_WITH)}")
        if decision not in DECISIONS:
            raise SaafError("decision", f"{decision!r}: choose one of {', '.join(DECISIONS)}")
        if surfaces not in SURFACES:
            raise SaafError("surfaces", f"{surfaces!r}: choose one of {', '.join(SURFACES)}")
        self.decision = decision
        self.surfaces = surfaces
        self._code_witness: CodeWitness | None = None
        self.scene = scene
        self.gaussians = gaussians
        self.features = features.detach().float()
        self.space = space
        self.encoder = encoder
        self.labels = labels
        self.retrieve_with = retrieve_with
        self.ask_one = ask_one
        self.run_path = run_path
        self._rgb_renderer = rgb_renderer
        self.track_ids = np.asarray(space.prototypes.track_ids, np.int64)
        # The codes the space's own scorers compare against (best-frame or mean prototypes).
        self.prototypes = np.asarray(space.reference_codes, np.float32)
        self.names = {int(t): most_specific_label(labels.get(int(t), []), int(t)) for t in self.track_ids}
        self._np_feats = self.features.numpy()
        self._np_means = gaussians["means"].numpy()
        self._np_opac = gaussians["opacities"].numpy()
        self.voxel = default_voxel(self._np_means)
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = cache_size
        self.max_candidates = max_candidates
        self.candidate_ratio = candidate_ratio
        self._text_bank = dict(text_bank or {})
        self.candidate_source = candidate_source
        self._label_bank: LabelBank | None = None
        # labels.json "kind" per instance (absent = object): no background track is an object's candidate.
        self.background_tracks = frozenset(int(t) for t in background_tracks)

    @property
    def tau(self) -> float:
        """The retrieval threshold: the space's calibrated one (calibration.json), never a copy."""
        return float(self.space.tau)

    def label_texts(self, track_id: int) -> list[str]:
        """The label texts of ``track_id`` (its name when it has none), each encoded into the text bank
        (features/text.npz, else encoded once)."""
        texts = [lab["text"] for lab in self.labels.get(int(track_id), []) if lab.get("text")]
        texts = texts or [self.names[int(track_id)]]
        missing = [t for t in texts if t not in self._text_bank]
        if missing:
            feats = np.asarray(self.encoder.encode_texts(missing), np.float32)
            self._text_bank.update(zip(missing, feats, strict=True))
        return texts

    def label_features(self, track_id: int) -> np.ndarray:
        """[L, D] encoder features of the labels of ``track_id``."""
        return np.stack([self._text_bank[t] for t in self.label_texts(track_id)])

    @property
    def label_bank(self) -> LabelBank:
        """Every track's label features with the calibrated candidate margin (built on first use)."""
        if self._label_bank is None:
            texts_of = {int(t): self.label_texts(int(t)) for t in self.track_ids}
            self._label_bank = LabelBank.build(
                self.track_ids, texts_of, self._text_bank, background=self.background_tracks
            )
        return self._label_bank

    @property
    def code_witness(self) -> CodeWitness:
        """The space's scorer measured on the label bank's texts (its spread, for the fused decision)."""
        if self._code_witness is None:
            bank = self.label_bank
            _, first = np.unique(bank.texts, return_index=True)
            self._code_witness = CodeWitness.of(self.space, bank.feats[np.sort(first)])
        return self._code_witness

    @classmethod
    def load(
        cls, run: str | Path | Run, field: str = "field", autoencoder: str = "autoencoder"
    ) -> LanguageField:
        """Load ``RUN/<field>/language.pt`` with the splat, the space ``RUN/<autoencoder>``, the labels and
        the run's text encoder."""
        from saaf.autoencoder import Space
        from saaf.features import load_encoder_for
        from saaf.field.train import load_splat

        run = run if isinstance(run, Run) else Run.open(run)
        state = read_torch(run.require(field) / "language.pt")
        gs = load_splat(run.require("splat"))
        feats = state["features"]
        if feats.shape[0] != gs["means"].shape[0]:
            raise SaafError(
                run.stage_dir(field) / "language.pt",
                f"has {feats.shape[0]} features for {gs['means'].shape[0]} Gaussians; re-run 'saaf field'",
            )
        space = Space.load(run.require(autoencoder))
        space.tau  # noqa: B018 - a calibration without tau is named now, not at the first query
        if feats.shape[1] != space.code_dim:
            raise SaafError(
                run.stage_dir(field) / "language.pt",
                f"features are {feats.shape[1]}-d but the space '{autoencoder}' has {space.code_dim}-d codes",
            )
        label_data = read_labels(run.require("labels"))
        labels, kinds = labels_by_track(label_data), label_data["instances"]
        text = read_text_features(run.require("features"))
        bank = {str(t): f.astype(np.float32) for t, f in zip(text["texts"], text["feats"], strict=True)}
        return cls(
            scene=run.load_scene(),
            gaussians=gs,
            features=feats,
            space=space,
            encoder=load_encoder_for(run),
            labels=labels,
            run_path=run.path,
            rgb_renderer=_SplatRGB(run.stage_dir("splat")),
            text_bank=bank,
            background_tracks=[int(i["track_id"]) for i in kinds if i.get("kind") == "background"],
        )

    # ---- rendering -------------------------------------------------------------------------------------
    def _check_view(self, view: int) -> None:
        if not isinstance(view, int | np.integer) or not 0 <= int(view) < len(self.scene.frames):
            raise SaafError(
                "--view", f"view {view} out of range; the scene has views 0..{len(self.scene.frames) - 1}"
            )

    def render_view(self, view: int) -> tuple[np.ndarray, np.ndarray]:
        """Feature map of ``view`` at the scene's full resolution: ([H, W, d], alpha [H, W]), cached."""
        from saaf.field.train import render_features

        self._check_view(view)
        view = int(view)
        if view in self._cache:
            self._cache.move_to_end(view)
            return self._cache[view]
        with torch.no_grad():
            img, alpha = render_features(self.gaussians, self.features, self.scene.frames[view].camera)
        out = (img.numpy().astype(np.float32), alpha.numpy().astype(np.float32))
        self._cache[view] = out
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    def render_rgb(self, view: int) -> np.ndarray:
        """[H, W, 3] uint8 rendered colours of ``view`` (the scene's photo when no splat renderer is set)."""
        self._check_view(view)
        if self._rgb_renderer is not None:
            rgb = self._rgb_renderer(self.scene.frames[int(view)].camera)
        else:
            rgb = self.scene.load_image(int(view))
        return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def overlay(
        self, view: int, mask: np.ndarray | None, color: tuple[int, int, int] = (255, 0, 255)
    ) -> np.ndarray:
        """[H, W, 3] uint8 rendered view with ``mask`` [H, W] tinted in ``color`` and the rest dimmed (a tint
        alone can look like the object's own colour)."""
        rgb = self.render_rgb(view).astype(np.float32)
        if mask is not None:
            rgb[~mask] *= 0.35
            rgb[mask] = 0.6 * rgb[mask] + 0.4 * np.asarray(color, np.float32)
        return rgb.astype(np.uint8)

    # ---- queries ---------------------------------------------------------------------------------------
    def encode_text(self, text: str) -> tuple[np.ndarray, dict[str, float]]:
        """Code [d] of ``text`` and the ms spent encoding and compressing it."""
        _, q, timings = self.encode(text)
        return q, timings

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        """Text feature [D] and code [d] of ``text``, and the ms spent encoding and compressing it."""
        t0 = time.perf_counter()
        feat = np.asarray(self.encoder.encode_texts([text]), np.float32)
        t1 = time.perf_counter()
        q = np.asarray(self.space.encode(feat), np.float32)[0]
        t2 = time.perf_counter()
        return feat[0], q, {"encode": (t1 - t0) * 1e3, "compress": (t2 - t1) * 1e3}

    def candidates_for(self, q: np.ndarray, feature: np.ndarray | None = None) -> list[Candidate]:
        """Instances the query may mean, best first, at most ``max_candidates``.

        With the query's text ``feature`` [D] and ``candidate_source="labels"`` (the default): the instances
        whose own labels come within the calibrated margin of the best one (saaf.query.candidates says why).
        Otherwise, the paper's reading: instances whose prototypes point along the code ``q`` [d].

        Kept: prototypes with ``cos >= candidate_ratio * best cos`` (and cos > 0), at least the best one and
        at most ``max_candidates``. An ambiguous code sits between its candidates, often below tau for each,
        so tau itself would miss them. The relative cut was chosen over a natural-break cut (largest drop
        between sorted cosines) on held-out paraphrases of the built-in scene (benchmarks/paraphrases.json,
        16 ambiguous wordings): recall of the true objects 0.94 vs 0.87 at precision 0.98 vs 1.0.
        """
        if feature is not None and self.candidate_source == "labels":
            return self._bank_candidates(self.label_bank.scores(feature), q)
        cos = cosine_to(self.prototypes, q)
        order = np.argsort(-cos)
        best = float(cos[order[0]])
        keep = [k for k in order if cos[k] > 0 and cos[k] >= self.candidate_ratio * best] or [int(order[0])]
        return [
            Candidate(int(self.track_ids[k]), self.names[int(self.track_ids[k])], float(cos[k]))
            for k in keep[: self.max_candidates]
        ]

    def _bank_candidates(self, scores: np.ndarray, q: np.ndarray) -> list[Candidate]:
        """The label bank's candidates (LabelBank.select) for instance ``scores`` [T], at most
        ``max_candidates`` unless the cut falls inside a tie. Instances tied on their label scores (one
        label text on each of them, "a kind of container" on every object) are ranked by the code ``q``'s
        cosine to their prototypes and never split by the cap: the labels cannot tell them apart."""
        bank = self.label_bank
        keep = bank.select(scores, tiebreak=cosine_to(self.prototypes, q))
        n = min(self.max_candidates, len(keep))
        while n < len(keep) and scores[keep[n]] == scores[keep[n - 1]]:
            n += 1
        return [
            Candidate(int(bank.track_ids[k]), self.names[int(bank.track_ids[k])], float(scores[k]))
            for k in keep[:n]
        ]

    def query(self, text: str, view: int | None = None) -> QueryResult:
        """Answer ``text``: ambiguity (the space's calibrated scorer), candidates, and for ``view`` the mask;
        for a specific query also the Gaussians, box and centroid of the target."""
        if not isinstance(text, str) or not text.strip():
            raise SaafError("query", "empty query text")
        feat, q, timings = self.encode(text.strip())
        return self.query_code(q, view, text=text.strip(), timings=timings, feature=feat)

    def prototype(self, track_id: int) -> np.ndarray:
        """The prototype code [d] of the instance (track) ``track_id``."""
        return self.prototypes[int(np.flatnonzero(self.track_ids == int(track_id))[0])]

    def query_instance(self, track_id: int, view: int | None = None) -> QueryResult:
        """Closed-set retrieval of one track: its prototype code is the query."""
        if int(track_id) not in self.track_ids:
            raise SaafError("track", f"no track {track_id}; tracks are {', '.join(map(str, self.track_ids))}")
        q = self.prototype(track_id)
        res = self.query_code(q, view, text=self.names[int(track_id)], force_specific=True)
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
    ) -> QueryResult:
        """Score the code ``q`` [d] (of the text feature ``feature`` [D], when known): see :meth:`query`.
        ``force_specific`` skips the ambiguity test."""
        timings = dict(timings or {})
        if view is not None:
            self._check_view(view)
        t0 = time.perf_counter()
        decision = self.space.decide(q[None])  # the one scoring of this code
        score, threshold, scorer = float(decision.score[0]), float(decision.threshold), decision.scorer
        ambiguous = bool(decision.ambiguous[0])
        by_labels = feature is not None and self.candidate_source == "labels"
        if by_labels:
            bank = self.label_bank
            label_scores = bank.scores(feature)
            cands = self._bank_candidates(label_scores, q)
            if self.decision == "fused" and bank.witness_threshold is not None:
                score = fused_score(
                    score,
                    self.code_witness,
                    bank.witness(label_scores),
                    bank.witness_threshold.threshold,
                    bank.witness_scale,
                )
                threshold, scorer = 0.0, f"{decision.scorer}+labels"
                ambiguous = score > threshold
        else:
            cands = self.candidates_for(q, feature)
        ambiguous = ambiguous and not force_specific
        objects = [c for c in cands if c.track_id not in self.background_tracks]
        reason = "scorer"
        if ambiguous and cands and not objects:
            # A surface split into several background tracks (one per wall plane, a table's top and edge)
            # looks ambiguous between near-identical prototypes; clarification is for objects, so a query
            # whose every candidate is a background surface is answered with them instead of asked about.
            ambiguous, reason = False, "surfaces"
        elif ambiguous and by_labels and len(objects) == 1 and not self.ask_one:
            # The labels name one object within the calibrated margin: a question would offer one choice.
            # On the suite's held-out paraphrases (12 background-as-0 scenes) 6 of the 17 specific ones
            # the norm scorer flagged had a single candidate, none of the 52 ambiguous ones did.
            ambiguous, reason = False, "one candidate"
        target = cands[0] if cands and not ambiguous else None
        r = q
        by_target = target is not None and by_labels and self.retrieve_with == "target" and not force_specific
        if by_target and target.track_id not in self.background_tracks:
            r = self.prototype(target.track_id)
        rs = r[None]
        # A surface named alike on several planes ("wall": one background track per wall) is the union
        # of their prototypes: the query's own code, shrunk as ambiguous between them, points at none
        # (cos 0.99 of wall pixels to their own wall's prototype; "wall" was at IoU 0 on 5 of the 6 suite
        # scenes with background written as instances). The same when the verdict is specific (the fused
        # decision calls "the walls of the room" specific: one surface, several tracks).
        on_surface = target is not None and target.track_id in self.background_tracks
        if self.surfaces == "tied" and on_surface and by_labels and (by_target or reason == "surfaces"):
            # The tracks tied with the target on its best label, as LabelBank.witness counts every surface
            # as one: "the walls of the room" is the four walls, not the table and floor 0.06 below them.
            k = int(np.flatnonzero(bank.track_ids == target.track_id)[0])
            rs = np.stack([self.prototypes[j] for j in bank.tied_surfaces(label_scores, k)])
            r = rs[0]
        elif self.surfaces == "candidates" and (
            reason == "surfaces" or (by_target and cands and not objects)
        ):
            rs = np.stack([self.prototype(c.track_id) for c in cands])
            r = rs[0]
        t1 = time.perf_counter()
        mask = None
        render_ms = 0.0
        pixel_ms = 0.0
        if view is not None:
            r0 = time.perf_counter()
            fmap, _ = self.render_view(int(view))
            r1 = time.perf_counter()
            h, w, d = fmap.shape
            flat = fmap.reshape(-1, d)
            mask = np.any([cosine_to(flat, c) > self.tau for c in rs], axis=0).reshape(h, w)
            render_ms, pixel_ms = (r1 - r0) * 1e3, (time.perf_counter() - r1) * 1e3
        t2 = time.perf_counter()
        if ambiguous:
            sel_idx, box, centroid = np.zeros(0, np.int64), None, None
        else:
            sel = locate_union(self._np_means, self._np_feats, self._np_opac, rs, self.tau, self.voxel)
            sel_idx, box, centroid = sel.indices, sel.box, sel.centroid
        t3 = time.perf_counter()
        timings.update(score=(t1 - t0) * 1e3 + pixel_ms, render=render_ms, locate=(t3 - t2) * 1e3)
        return QueryResult(
            text=text,
            view=None if view is None else int(view),
            ambiguous=ambiguous,
            norm=float(np.linalg.norm(q)),
            score=score,
            candidates=cands,
            mask=mask,
            gaussians=sel_idx,
            box=box,
            centroid=centroid,
            code=q,
            timings=timings,
            track_id=None if target is None else target.track_id,
            threshold=threshold,
            scorer=scorer,
            reason=reason,
            retrieval_code=r,
            retrieval_codes=rs,
        )


class _SplatRGB:
    """Renders the splat's colours for overlays (the splat package's own renderer, loaded on first use)."""

    def __init__(self, splat_dir: Path) -> None:
        self.splat_dir = splat_dir
        self._gaussians = None

    def __call__(self, camera: Any) -> np.ndarray:
        from saaf.splat import Gaussians

        if self._gaussians is None:
            self._gaussians = Gaussians.load(self.splat_dir)
        with torch.no_grad():
            rgb = self._gaussians.render(camera)["rgb"]
        return rgb.detach().cpu().numpy() if hasattr(rgb, "detach") else np.asarray(rgb)


def most_specific_label(labels: list[dict[str, str]], track_id: int) -> str:
    """The first label of the most specific level present, or "object <id>" for an unlabelled track."""
    for level in LEVELS:
        for lab in labels:
            if lab.get("level") == level and lab.get("text"):
                return str(lab["text"])
    return labels[0]["text"] if labels else f"object {track_id}"
