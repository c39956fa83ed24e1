"""The learner service (``tfd learner``): the update, its losses and checkpoints."""
