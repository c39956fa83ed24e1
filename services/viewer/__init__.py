"""The viewer service (``tfd viewer``): telemetry drawn in Rerun, the only Rerun code."""
