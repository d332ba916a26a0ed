"""The campaign file: which scenario, what is set on every point, the axes, the sampling, repeats.

```toml
scenario = "paper"            # a shipped scenario's name or a path (relative to this file)
repeat = 3                    # each point 3 times, faults.seed = seed + 0, 1, 2
[set]                         # --set assignments applied to every point
"timing.duration_s" = 2.0
[[axis]]
key = "drive.watchdog_ms"
values = [10, 20, 50]
[[axis]]
key = "plant.parameters.K"    # a range: sampled, or `steps` values in a grid
range = [80.0, 120.0]
scale = "linear"              # or "log"
steps = 3
[sample]
method = "grid"               # "random" | "lhs" | "sobol" (scipy.stats.qmc): n points, seeded
[expect]                      # bounds applied to every point, as a scenario's [expect]
max_error_after_5s_rad = 0.05
```

Axes with the same ``zip`` name vary together (one coordinate; in a grid, their lists pair up).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bridge.scenario import SCENARIO_DIR, ScenarioError, _format_error

#: The campaigns shipped with the package (the repository's scenarios/campaigns/ links here).
CAMPAIGN_DIR = SCENARIO_DIR / "campaigns"


class CampaignError(ScenarioError):
    """A campaign file that cannot be read or does not validate (one line, exit 2)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Axis(_Strict):
    key: str = Field(description="the dotted scenario key this axis sets (as --set)")
    values: list[Any] | None = Field(None, description="the values it takes")
    range: Annotated[list[float], Field(min_length=2, max_length=2)] | None = Field(
        None, description="[low, high]: sampled within it, or `steps` values in a grid"
    )
    scale: Literal["linear", "log"] = "linear"
    steps: Annotated[int, Field(ge=2)] | None = Field(None, description="grid values of a range axis")
    zip: str | None = Field(None, description="axes with the same zip name vary together")

    @model_validator(mode="after")
    def _one_kind(self) -> Axis:
        if (self.values is None) == (self.range is None):
            raise ValueError(f"axis {self.key!r}: expected exactly one of values or range")
        if self.values is not None and not self.values:
            raise ValueError(f"axis {self.key!r}: expected at least one value, found []")
        if self.range is not None:
            low, high = self.range
            if not low < high:
                raise ValueError(f"axis {self.key!r}: expected range [low, high] with low < high")
            if self.scale == "log" and low <= 0:
                raise ValueError(f"axis {self.key!r}: a log scale needs a range above 0, found {low}")
        return self


class Sample(_Strict):
    method: Literal["grid", "random", "lhs", "sobol"] = "grid"
    n: Annotated[int, Field(ge=1)] | None = Field(None, description="points (random, lhs, sobol)")
    seed: int = 0

    @model_validator(mode="after")
    def _n_when_sampled(self) -> Sample:
        if self.method != "grid" and self.n is None:
            raise ValueError(f"sample.method = {self.method!r} needs sample.n (how many points)")
        return self


class RunSpec(_Strict):
    """What each point runs: lockstep in one process by default; two-process lockstep over Zenoh."""

    transport: Literal["inprocess", "zenoh"] = "inprocess"
    timeout_factor: Annotated[float, Field(gt=0)] = Field(
        10.0, description="a point still running after this × its simulated duration is killed"
    )
    timeout_min_s: Annotated[float, Field(gt=0)] = Field(
        30.0,
        description="the timeout is never shorter than this: a point's fixed cost (process, plant "
        "load, files, plots) is about a second whatever its duration",
    )


class Campaign(_Strict):
    scenario: str
    set: dict[str, Any] = Field(default_factory=dict)
    axis: list[Axis] = Field(default_factory=list)
    sample: Sample = Field(default_factory=Sample)
    repeat: Annotated[int, Field(ge=1)] = 1
    expect: dict[str, float] = Field(default_factory=dict)
    run: RunSpec = Field(default_factory=RunSpec)
    source: str | None = Field(None, exclude=True)

    @model_validator(mode="after")
    def _zips_agree(self) -> Campaign:
        groups: dict[str, list[Axis]] = {}
        for axis in self.axis:
            if axis.zip is not None:
                groups.setdefault(axis.zip, []).append(axis)
        keys = [axis.key for axis in self.axis]
        duplicated = sorted({key for key in keys if keys.count(key) > 1})
        if duplicated:
            raise ValueError(f"axis {duplicated[0]!r} is given twice")
        if self.sample.method == "grid":
            for name, axes in groups.items():
                sizes = {_grid_size(axis) for axis in axes}
                if len(sizes) > 1:
                    raise ValueError(f"zip {name!r}: in a grid its axes need as many values each")
            for axis in self.axis:
                if axis.range is not None and axis.steps is None:
                    raise ValueError(f"axis {axis.key!r}: a range in a grid needs steps")
        return self


def _grid_size(axis: Axis) -> int:
    return len(axis.values) if axis.values is not None else int(axis.steps or 0)


def campaign_path(name: str | Path) -> Path:
    """A campaign file, or the name of a shipped one (``loss-tolerance``: scenarios/campaigns/)."""
    path = Path(name)
    shipped = CAMPAIGN_DIR / f"{name}.toml"
    if not path.exists() and path.suffix != ".toml" and shipped.is_file():
        return shipped
    return path


def shipped_campaigns() -> list[str]:
    return sorted(p.stem for p in CAMPAIGN_DIR.glob("*.toml"))


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate a campaign TOML file; errors are one line naming the file and the field."""
    path = campaign_path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise CampaignError(f"{path}: cannot read the campaign: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML: {exc}") from None
    try:
        campaign = Campaign.model_validate(data)
    except ValidationError as exc:
        raise CampaignError(_format_error(str(path), exc)) from None
    scenario = campaign.scenario
    if not Path(scenario).is_absolute() and (path.parent / scenario).is_file():
        scenario = str(path.parent / scenario)  # a path is relative to the campaign file
    return campaign.model_copy(update={"source": str(path), "scenario": scenario})
