"""Evaluation of a run (DESIGN.md §4): retrieval, ambiguity, clarification, 3D boxes, latency, baselines."""
