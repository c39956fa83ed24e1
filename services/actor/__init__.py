"""Simulator, policy and actor node (SPEC §1-3)."""
