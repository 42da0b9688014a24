"""Evaluation (docs/DESIGN.md §7): retrieval, ambiguity, clarification, 3D boxes, latency, baselines."""
