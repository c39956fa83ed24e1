"""Simulator, policy and actor node (docs/paper.md §1-3)."""
