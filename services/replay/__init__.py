"""The replay service (``tfd replay``): the experience store, samplers, snapshots and the log."""
