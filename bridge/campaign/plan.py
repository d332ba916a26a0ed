"""A campaign checked before its first point runs: every point's scenario, the plant check once per
distinct plant, and the FMU files that must travel to the workers.

:func:`plan_campaign` walks every point (each generated scenario through the scenario's model), runs
the plant check (:func:`bridge.cycle.plant_check.check_plant`) once for each distinct plant set-up
— the FMU file and every field the check reads, a plant parameter by name, not by value — and
names each FMU by a hash of its bytes, the name it has on the workers
(``Client.upload_file``). A bad axis, key, value or plant is one line naming the point
(:class:`~bridge.campaign.spec.CampaignError`, exit 2), and nothing has started.

A planned point holds its ``--set`` assignments, not its scenario: the worker rebuilds the scenario
from the base and the assignments, so the client's memory does not grow with the campaign.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.campaign.points import iter_points
from bridge.campaign.spec import Campaign, CampaignError
from bridge.cycle.plant import PlantError
from bridge.cycle.plant_check import check_plant, fmu_path_of
from bridge.scenario import Scenario, ScenarioError, load_scenario


@dataclass(frozen=True)
class PlannedPoint:
    index: int
    values: dict[str, Any]
    repeat: int
    seed: int
    assignments: tuple[str, ...]
    point_id: str
    rerun: str
    duration_s: float
    fmu_name: str


@dataclass
class Plan:
    campaign: Campaign
    base: dict[str, Any]  # the campaign's scenario as JSON, with its source
    points: list[PlannedPoint]
    fmus: dict[str, Path] = field(default_factory=dict)  # name on the workers -> file here
    plant_checks: int = 0


def fmu_name(path: Path) -> str:
    """The FMU's name on the workers: a hash of its bytes (two FMUs never share a name)."""
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return f"fjr-plant-{digest}.fmu"


def _check_key(scenario: Scenario, fmu: Path) -> str:
    """What the plant check reads: the FMU, the plant (parameters by name), joints, reference,
    disturbance and gear ratios."""
    plant = scenario.plant.model_dump(mode="json")
    plant["parameters"] = sorted(plant.get("parameters") or {})
    return json.dumps(
        {
            "fmu": str(fmu),
            "plant": plant,
            "node_ids": list(scenario.drive.node_ids),
            "gear_ratio": scenario.drive.gear_ratio,
            "reference": scenario.controller.model_dump(mode="json").get("reference"),
            "disturbance": scenario.disturbance.model_dump(mode="json"),
        },
        sort_keys=True,
        default=str,
    )


def plan_campaign(campaign: Campaign) -> Plan:
    """Every point validated and every distinct plant checked; raises CampaignError (one line)."""
    try:
        base = load_scenario(campaign.scenario)
    except ScenarioError as exc:
        raise CampaignError(f"{campaign.source}: scenario: {exc}") from None
    base_data = base.model_dump(mode="json")
    base_data["source"] = base.source
    checked: set[str] = set()
    names: dict[Path, str] = {}
    plan = Plan(campaign, base_data, [])
    for point in iter_points(campaign):
        scenario = point.scenario
        where = f"{campaign.source}: point {point.index + 1} ({_values(point.values)})"
        try:
            fmu = fmu_path_of(scenario).resolve()
        except (PlantError, ScenarioError) as exc:
            raise CampaignError(f"{where}: {exc}") from None
        key = _check_key(scenario, fmu)
        if key not in checked:
            check = check_plant(scenario)
            plan.plant_checks += 1
            if not check.ok:
                more = f" (and {len(check.errors) - 1} more)" if len(check.errors) > 1 else ""
                raise CampaignError(f"{where}: plant check: {check.errors[0]}{more}")
            checked.add(key)
        if fmu not in names:
            names[fmu] = fmu_name(fmu)
            plan.fmus[names[fmu]] = fmu
        plan.points.append(
            PlannedPoint(
                point.index,
                point.values,
                point.repeat,
                point.seed,
                point.assignments,
                point.point_id,
                point.rerun,
                scenario.timing.duration_s,
                names[fmu],
            )
        )
    if not plan.points:
        raise CampaignError(f"{campaign.source}: the campaign has no points")
    return plan


def _values(values: dict[str, Any]) -> str:
    return ", ".join(f"{key}={value!r}" for key, value in values.items()) or "every point"
