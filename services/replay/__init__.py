"""The replay service (``tfd replay``): the experience store, samplers and snapshots."""
