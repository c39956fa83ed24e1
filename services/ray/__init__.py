"""A run on a Ray cluster: ``tfd ray up|scale|down`` (docs/operations.md, "On a Ray cluster").

Each service is a named, detached Ray actor (``tfd/<run>/<service>`` in the ``tfd`` namespace)
that owns the real ``tfd <service>`` process (:mod:`services.ray.owner`); :mod:`services.ray.
placement` says, from the run's configuration, what each asks of Ray, and :mod:`services.ray.
driver` starts, resizes and stops a run. Only :mod:`~services.ray.owner` and
:mod:`~services.ray.driver` import Ray, so the base install works without it.
"""
