"""A campaign's points: each a list of ``--set`` assignments on its scenario, validated before any runs.

Coordinates: every independent axis (a zip group counts once) is one dimension. A grid is the
product of their values; ``random`` (numpy's seeded generator), ``lhs`` and ``sobol``
(``scipy.stats.qmc``, seeded, scrambled) draw ``n`` points in the unit cube, mapped onto each axis:
a range linearly or logarithmically, a list of values by equal shares. Each point is run ``repeat``
times with ``faults.seed`` = the scenario's seed + the repeat's index. A point's id is a hash of its
resolved scenario, so the same point in two campaigns (or after ``--resume``) has the same id.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import shlex
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import qmc

from bridge.campaign.spec import Axis, Campaign, CampaignError
from bridge.scenario import Scenario, ScenarioError, load_scenario, with_assignments


@dataclass(frozen=True)
class Point:
    """One run of the campaign: its axis values, repeat, seed and resolved scenario."""

    index: int
    values: dict[str, Any]  # axis key -> value
    repeat: int
    seed: int
    assignments: tuple[str, ...]  # the --set assignments, [set] first, then the axes, then the seed
    scenario: Scenario
    point_id: str
    rerun: str  # the fjr run command that reruns this point by hand


def toml_value(value: Any) -> str:
    """``value`` written as TOML (what ``--set`` reads back to the same value)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value) or math.isinf(value):
            return {True: "inf", False: "-inf"}[value > 0] if math.isinf(value) else "nan"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(item) for item in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise CampaignError(f"cannot write {value!r} as a TOML value")


def _assignment(key: str, value: Any) -> str:
    return f"{key}={toml_value(value)}"


def _dimensions(axes: list[Axis]) -> list[list[Axis]]:
    """The independent dimensions: each axis alone, or the axes of one zip group together."""
    dims: list[list[Axis]] = []
    by_zip: dict[str, list[Axis]] = {}
    for axis in axes:
        if axis.zip is None:
            dims.append([axis])
        elif axis.zip in by_zip:
            by_zip[axis.zip].append(axis)
        else:
            by_zip[axis.zip] = [axis]
            dims.append(by_zip[axis.zip])
    return dims


def _grid_values(axis: Axis) -> list[Any]:
    if axis.values is not None:
        return list(axis.values)
    low, high = axis.range  # type: ignore[misc]
    steps = int(axis.steps or 2)
    if axis.scale == "log":
        return [float(v) for v in np.geomspace(low, high, steps)]
    return [float(v) for v in np.linspace(low, high, steps)]


def _at(axis: Axis, u: float) -> Any:
    """The axis's value at the unit coordinate ``u`` in [0, 1)."""
    if axis.values is not None:
        return axis.values[min(len(axis.values) - 1, int(u * len(axis.values)))]
    low, high = axis.range  # type: ignore[misc]
    if axis.scale == "log":
        return float(low * (high / low) ** u)
    return float(low + u * (high - low))


def unit_samples(method: str, n: int, dims: int, seed: int) -> np.ndarray:
    """``n`` points in [0, 1)^dims: numpy's seeded generator, or scipy.stats.qmc's LHS / Sobol."""
    if dims == 0:
        return np.zeros((n, 0))
    if method == "random":
        return np.random.default_rng(seed).random((n, dims))
    if method == "lhs":
        return qmc.LatinHypercube(d=dims, seed=seed).random(n)
    if method == "sobol":
        return qmc.Sobol(d=dims, scramble=True, seed=seed).random(n)
    raise CampaignError(f"sample.method {method!r}: expected grid, random, lhs or sobol")


def axis_values(campaign: Campaign) -> list[dict[str, Any]]:
    """Every combination of axis values the campaign's sampling gives, in order (no repeats)."""
    dims = _dimensions(campaign.axis)
    if campaign.sample.method == "grid":
        per_dim = [list(zip(*(_grid_values(axis) for axis in dim), strict=True)) for dim in dims]
        combos = []
        for choice in itertools.product(*per_dim):
            combo = {}
            for dim, values in zip(dims, choice, strict=True):
                combo.update({axis.key: value for axis, value in zip(dim, values, strict=True)})
            combos.append(combo)
        return combos
    sample = campaign.sample
    units = unit_samples(sample.method, int(sample.n or 0), len(dims), sample.seed)
    return [
        {axis.key: _at(axis, float(row[d])) for d, dim in enumerate(dims) for axis in dim} for row in units
    ]


def point_id(scenario: Scenario) -> str:
    """A hash of the resolved scenario (its JSON with sorted keys): the same point, the same id."""
    text = json.dumps(scenario.model_dump(mode="json"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def campaign_points(campaign: Campaign) -> list[Point]:
    """Every point, validated: a bad key or value is one line naming the point, before any runs."""
    return list(iter_points(campaign))


def iter_points(campaign: Campaign) -> Iterator[Point]:
    """The points one by one (a campaign of 10 000 points need not hold 10 000 scenarios)."""
    try:
        base = load_scenario(campaign.scenario)
    except ScenarioError as exc:
        raise CampaignError(f"{campaign.source}: scenario: {exc}") from None
    modes = {campaign.set.get("timing.mode", base.timing.mode)}
    modes |= {value for axis in campaign.axis if axis.key == "timing.mode" for value in axis.values or ()}
    if "realtime" in modes:
        raise CampaignError(
            f"{campaign.source}: timing.mode = 'realtime' is refused in a campaign: a shared worker "
            "cannot keep a 1 kHz deadline (run realtime points one by one with fjr run)"
        )
    common = [_assignment(key, value) for key, value in campaign.set.items()]
    if "outputs.plots" not in campaign.set and not any(axis.key == "outputs.plots" for axis in campaign.axis):
        # Two PNGs per point cost ~0.5 s of CPU (more than a 5 s point's own run) and are rarely
        # looked at; a kept folder is rerun by its `rerun` line with plots on.
        common.append("outputs.plots=false")
    if "outputs.mcap" not in campaign.set and not any(axis.key == "outputs.mcap" for axis in campaign.axis):
        # A recording per point doubles what a point writes and costs its spool CPU the workers want.
        common.append("outputs.mcap=false")
    if campaign.expect:
        common += [_assignment(f"expect.{key}", value) for key, value in campaign.expect.items()]
    if campaign.run.transport != base.transport.kind:
        common.append(_assignment("transport.kind", campaign.run.transport))
    kinds = {campaign.run.transport, campaign.set.get("transport.kind")}
    kinds |= {value for axis in campaign.axis if axis.key == "transport.kind" for value in axis.values or ()}
    if "zenoh" in kinds and "timing.sched_fifo_lockstep" not in campaign.set:
        # Two-process lockstep hosts take SCHED_FIFO by default (~25 % faster alone); on a shared
        # worker a point that spins at realtime priority would starve the others and Dask itself.
        common.append("timing.sched_fifo_lockstep=false")
    count = 0
    seen: set[str] = set()
    for values in axis_values(campaign):
        for repeat in range(campaign.repeat):
            assignments = [*common, *(_assignment(key, value) for key, value in values.items())]
            try:
                scenario = with_assignments(base, assignments)
                seed = scenario.faults.seed + repeat
                if campaign.repeat > 1:
                    assignments.append(_assignment("faults.seed", seed))
                    scenario = with_assignments(base, assignments)
            except ScenarioError as exc:
                where = ", ".join(f"{k}={toml_value(v)}" for k, v in values.items()) or "every point"
                raise CampaignError(f"{campaign.source}: point {count + 1} ({where}): {exc}") from None
            pid = point_id(scenario)
            if pid in seen:
                raise CampaignError(
                    f"{campaign.source}: point {count + 1} ({values}) is the same run as an "
                    "earlier one (two axis values that resolve alike)"
                )
            seen.add(pid)
            sets = (f"--set {shlex.quote(a)}" for a in assignments)
            rerun = " ".join(["fjr run", shlex.quote(campaign.scenario), *sets])
            yield Point(count, dict(values), repeat, seed, tuple(assignments), scenario, pid, rerun)
            count += 1
