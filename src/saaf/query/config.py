"""``QueryConfig``: how a trained run is queried, written once for ``saaf query``, ``chat``, ``serve``,
``view``, ``eval`` and the Python API (their options are generated from these fields)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from saaf.calibration.decision import DECISIONS
from saaf.errors import SaafError
from saaf.pipeline import Run, check_out_name, check_range

if TYPE_CHECKING:
    from saaf.query import LanguageField

CANDIDATE_SOURCES = ("labels", "codes")
RETRIEVE_WITH = ("target", "query")
# A specific answer about a background surface is the union over: "tied", the background tracks tied with
# the target on its best label (LabelBank.tied_surfaces); "candidates", every candidate when all are
# surfaces (the rule before, which also took the table and floor within the margin of "the walls").
SURFACES = ("tied", "candidates")
# Where a 3D box comes from (QueryConfig.box).
BOXES = ("track", "gaussians")


@dataclass(frozen=True)
class QueryConfig:
    """Which parts of a run answer a query, and how (docs/DESIGN.md §6).

    ``retrieve_with`` "target": measured on the scene suite's held-out paraphrases (fast preset, 12
    background-as-0 scenes), a paraphrase's code often sits between two instances or below tau (the text
    encoder places "the cup in fire-engine red" 0.54 from the red mug's prototype), while the label bank
    names the right instance for 101 of 106 specific paraphrases vs 95 of 106 for the code's nearest
    prototype (benchmarks/suite_bench.py).
    """

    field: str = "field"
    """Run sub-folder of the language field."""
    autoencoder: str = "autoencoder"
    """Run sub-folder of the feature space."""
    calibration: str | None = None
    """Run sub-folder of the space's calibration (None: the space's own, calibration[_<suffix>])."""
    decision: Literal["fused", "scorer"] = "fused"
    """Ambiguity decision: 'fused' (the space's scorer and the label bank's witness together,
    saaf.calibration.decision) or 'scorer' (the space's scorer alone, the paper's test)."""
    candidate_source: Literal["labels", "codes"] = "labels"
    """Who names a query's candidates: 'labels' (each instance's own labels, within the calibrated
    margin) or 'codes' (the prototypes the query's code points along, the paper's reading)."""
    retrieve_with: Literal["target", "query"] = "target"
    """Code a specific answer's pixels and Gaussians are selected with: 'target' (the prototype of the
    object the labels name) or 'query' (the query's own code, the paper's)."""
    ask_one: bool = False
    """Keep the scorer's 'ambiguous' when the labels offer a single object (the paper's test alone);
    by default such a query is answered with that object."""
    surfaces: Literal["tied", "candidates"] = "tied"
    """A specific answer about a background surface: 'tied' (every background track tied with the target
    on its best label, one wall per track) or 'candidates' (every candidate when all are surfaces)."""
    max_candidates: int = 5
    """Most candidates offered for an ambiguous query (a tie on the labels is never split)."""
    candidate_ratio: float = 0.5
    """With candidate_source 'codes': keep prototypes with cos >= this x the best cos."""
    cache_size: int = 32
    """Rendered feature maps kept in memory (one per view)."""
    box: Literal["track", "gaussians"] = "track"
    """Where an answer's 3D box comes from: 'track' (the pixels of the track it resolves to, back-projected
    with the scene's depth, or depth rendered from the splat, computed per track at load:
    saaf.query.boxes.track_boxes) or 'gaussians' (the selected Gaussians' centres +- box_sigmas standard
    deviations, the box before). An answer over several tracks (walls) always uses 'gaussians'.
    benchmarks/box_bench.py compares them (box IoU with the scene's depth: room 0.39 -> 0.86, four table
    tops 0.70 -> 0.97; with depth rendered from the fast splat 0.57 and 0.80)."""
    box_sigmas: float = 2.0
    """A 3D box spans its Gaussians' centres +- this many standard deviations along each axis (0: the box
    of the centres, which falls short of the object: saaf.query.boxes.locate gives the measurement); the
    box of box 'gaussians' and of answers without a track box."""
    parser: Literal["grammar", "llm"] = "grammar"
    """Who parses a query into head, relations and anchors (docs/QUERIES.md): 'grammar' (saaf's own, no
    network) or 'llm' (an OpenAI-compatible chat endpoint: $OPENAI_BASE_URL, $SAAF_VLM_MODEL and
    $OPENAI_API_KEY, as the VLM labeller reads them; its answers validated against the same schema)."""

    def __post_init__(self) -> None:
        check_out_name(self.field, "field", "--field")
        check_out_name(self.autoencoder, "autoencoder", "--autoencoder")
        if self.calibration is not None:
            check_out_name(self.calibration, "calibration", "--calibration")
        for option, value, choices in (
            ("--decision", self.decision, DECISIONS),
            ("--candidate-source", self.candidate_source, CANDIDATE_SOURCES),
            ("--retrieve-with", self.retrieve_with, RETRIEVE_WITH),
            ("--surfaces", self.surfaces, SURFACES),
            ("--parser", self.parser, ("grammar", "llm")),
            ("--box", self.box, BOXES),
        ):
            if value not in choices:
                raise SaafError(option, f"{value!r}: choose one of {', '.join(choices)}")
        check_range("--max-candidates", self.max_candidates, 1, integer=True)
        check_range("--candidate-ratio", self.candidate_ratio, 0, 1)
        check_range("--cache-size", self.cache_size, 0, integer=True)
        check_range("--box-sigmas", self.box_sigmas, 0, 10)

    def setup(self, run: str | Path | Run) -> LanguageField:
        """The query model of ``run`` under these settings (every threshold read from its calibration)."""
        from saaf.query import LanguageField  # the package's export: field.py imports this module

        return LanguageField.load(run, self)
