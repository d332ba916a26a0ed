"""Campaigns: many runs of one scenario over axes of ``--set`` values, seeds and samples (issue 22).

A room above :mod:`bridge.run`: a campaign point is a scenario with ``--set`` assignments, run by
``run_scenario`` (the code path of ``fjr run``); nothing below knows campaigns exist.

* :mod:`bridge.campaign.spec`: the campaign file (TOML), validated like a scenario;
* :mod:`bridge.campaign.points`: its points — grid, random, Latin hypercube or Sobol samples of
  the axes (``scipy.stats.qmc``), repeats with the fault seed varied — each with its resolved
  scenario, point id and the ``fjr run … --set …`` command that reruns it.
"""
