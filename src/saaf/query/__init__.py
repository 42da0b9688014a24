"""Queries on a language field: ambiguity, candidates, masks, 3D boxes, and the clarification dialogue."""

from saaf.query.config import QueryConfig
from saaf.query.dialogue import Dialogue, Turn, clarification_question
from saaf.query.field import Candidate, LanguageField, QueryResult, mask_to_rle, rle_to_mask

__all__ = [
    "Candidate",
    "Dialogue",
    "LanguageField",
    "QueryConfig",
    "QueryResult",
    "Turn",
    "clarification_question",
    "mask_to_rle",
    "rle_to_mask",
]
