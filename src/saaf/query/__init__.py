"""Queries on a language field: ambiguity, candidates, masks, 3D boxes, the clarification dialogue, and the
query model for relations, plurals, counts, negation and absence (QueryModel)."""

from saaf.query.compose import Answer, QueryModel
from saaf.query.config import QueryConfig
from saaf.query.dialogue import Dialogue, Turn, clarification_question
from saaf.query.field import Candidate, LanguageField, QueryResult, mask_to_rle, rle_to_mask
from saaf.query.parse import Parse, Relation, parse

__all__ = [
    "Answer",
    "Candidate",
    "Dialogue",
    "LanguageField",
    "Parse",
    "QueryConfig",
    "QueryModel",
    "QueryResult",
    "Relation",
    "Turn",
    "clarification_question",
    "mask_to_rle",
    "parse",
    "rle_to_mask",
]
