"""The viewer service (its issue builds it; see docs/architecture.md)."""
