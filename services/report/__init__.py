"""``tfd report``: the paper's Table 1 and Fig. 6-8 from run records (docs/paper.md §6, §7).

Definitions (the paper's, made exact; :mod:`services.report.stats` holds the maths):

- **number of successes** at episode ``k`` (0-based position after ordering by the ``episode``
  field): successful episodes among the last 100, i.e. positions ``k-99 .. k``; fewer at the start.
- **Max**: the largest number of successes over the run.
- **Avg**, **Var**: mean and population variance (ddof = 0) of the number of successes over the
  1,000 episodes centred on the first position ``m`` where Max occurs: positions
  ``[m - 500, m + 500)`` intersected with ``[0, n)`` (500 before ``m``, ``m`` itself, 499 after).

Modules: :mod:`~services.report.records` reads ``episodes.jsonl``, ``config.toml`` and
``tfd eval --json`` files; :mod:`~services.report.stats` is pure maths;
:mod:`~services.report.table` holds the paper's figures and the Markdown / JSON tables;
:mod:`~services.report.plots` draws the PNGs; :mod:`~services.report.command` ties them together.
"""
