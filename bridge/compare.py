"""`fjr compare`: the paper's BSS controller and the fuzzy baseline on the same scenario.

Both approximators run through the in-process loop (:func:`bridge.cycle.loop.run_closed_loop`),
with identical plant, gains, reference and disturbances; only Φ changes. The result is a folder::

    metrics.json            {"format": "fjr-hil/compare/1", ..., "bss": {...}, "fuzzy": {...}}
    metrics.md              the same figures as a Markdown table
    drive_<a>.csv           the drive's per-step record (q, qd, qm, qmd, tau_cmd, tau_applied, saturated, …)
    controller_<a>.csv      the controller's per-step record (q_d, e, u, λ1, v1, ‖Θ̂1‖, ‖Θ̂2‖)
    theta_<a>.npz           Θ̂1, Θ̂2 at every step, arrays (steps, n_joint, weights), and t
    tracking_<a>.png        q against q_d (dashed) per joint, error panel
    torque_<a>.png          u per joint with the ±limit drawn
    theta_<a>.png           Θ̂ components (BSS: every weight, the paper's Θ̂ figure) or ‖Θ̂‖ (fuzzy)
    error_compare.png       e(t) of both controllers on one axis per joint

A run that diverges (the FMU fails, the plant state or the torque becomes non-finite, the feedback
leaves the wire's range) does not abort the comparison: it is re-run deterministically up to the last
completed step and reported with ``"diverged": true`` and the time it diverged. The public format of
``metrics.json`` is documented in docs/reproduction.md.
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.cycle.loop import LoopResult, run_closed_loop
from bridge.cycle.plant import PlantStepError
from bridge.protocol import FrameError
from bridge.results.jsonio import finite_or_null, write_json
from bridge.results.metrics import percentile
from bridge.results.plots import plot_error_compare, plot_theta, plot_torque, plot_tracking
from bridge.scenario import Scenario, ScenarioError, load_scenario, plant_parameters
from controller import ControllerInputError, make_controller
from fmu_plant.nominal import default_parameters, inertia_matrix

FORMAT = "fjr-hil/compare/1"
APPROXIMATORS = ("bss", "fuzzy")
#: The acceptance bounds of paper-math §6.4 (reported as a pass/fail per controller).
ACCEPT_MAX_ERROR_RAD = 0.05
ACCEPT_TORQUE_AFTER_S = 5.0

#: Errors that mean "this closed loop diverged", not "the input is wrong".
DIVERGENCE_ERRORS: tuple[type[BaseException], ...] = (
    PlantStepError,
    FloatingPointError,
    FrameError,
    ControllerInputError,
)


@dataclass
class ApproximatorRun:
    """One controller's run: its result (possibly truncated) and how it ended."""

    approximator: str
    result: LoopResult | None
    diverged: bool
    divergence_time_s: float | None
    divergence_reason: str | None


def _run_one(scenario: Scenario, quantize: bool) -> ApproximatorRun:
    """Run the loop; on divergence re-run up to the last completed cycle (the loop is deterministic)."""
    approximator = scenario.controller.approximator
    last_cycle = [-1]

    def on_cycle(k: int, _n_steps: int) -> None:
        last_cycle[0] = k

    try:
        # A diverging loop overflows on its way to the non-finite value that stops it: expected, quiet.
        with np.errstate(over="ignore", invalid="ignore"):
            result = run_closed_loop(
                scenario, quantize=quantize, record_theta=True, time_steps=not quantize, on_cycle=on_cycle
            )
        return ApproximatorRun(approximator, result, False, None, None)
    except DIVERGENCE_ERRORS as exc:
        reason = f"{type(exc).__name__}: {exc}"
    completed = last_cycle[0] + 1
    step_s = scenario.timing.step_s
    divergence_time_s = completed * step_s
    if completed == 0:
        return ApproximatorRun(approximator, None, True, 0.0, reason)
    shorter = scenario.with_overrides(**{"timing.duration_s": completed * step_s})
    with np.errstate(over="ignore", invalid="ignore"):
        result = run_closed_loop(shorter, quantize=quantize, record_theta=True, time_steps=not quantize)
    return ApproximatorRun(approximator, result, True, divergence_time_s, reason)


def nominal_input_gains(scenario: Scenario, q2_rad: float = 0.0) -> tuple[list[list[float]], list[float]]:
    """G0 = D0⁻¹·r·K of the built-in planar-arm plant at q2 = ``q2_rad``, and J0 = diag(J).

    These are the values ``input_gain_scaling = "nominal"`` and ``"nominal_model"`` need
    (docs/controller.md); D0 is the
    inertia matrix of docs/fmu.md (coupling = 1), or diag(I + m·lc²) for decoupled joints.
    Parameters missing from the preset/overrides take the built-in FMU's declared defaults.
    """
    p = {**default_parameters(), **plant_parameters(scenario)}
    inertia = inertia_matrix(p, q2_rad)
    r_k = np.diag([float(p["r[1]"]) * float(p["K[1]"]), float(p["r[2]"]) * float(p["K[2]"])])
    gain = np.linalg.solve(inertia, r_k)
    return gain.tolist(), [float(p["J[1]"]), float(p["J[2]"])]


def _theta_stack(arrays: list[np.ndarray], n_joint: int) -> np.ndarray:
    if not arrays:
        return np.zeros((0, n_joint, 0))
    return np.stack(arrays)


def _approximator_metrics(run: ApproximatorRun, scenario: Scenario) -> dict[str, Any]:
    n = scenario.n_joint
    count = make_controller(scenario.controller).adaptive_parameter_count
    metrics: dict[str, Any] = {
        "approximator": run.approximator,
        "adaptive_parameter_count": count,
        "diverged": run.diverged,
        "divergence_time_s": run.divergence_time_s,
        "divergence_reason": run.divergence_reason,
    }
    if run.result is None:
        nan_list = [math.nan] * n
        metrics.update(
            rms_error_rad=nan_list, max_error_after_5s_rad=nan_list, rms_error_0_5s_rad=nan_list,
            max_error_0_5s_rad=nan_list, max_abs_torque_after_1s_nm=nan_list, saturated_fraction=math.nan,
            max_abs_error_rad=nan_list, max_abs_torque_after_5s_nm=nan_list, theta1_norm_max=nan_list,
            theta2_norm_max=nan_list, theta1_norm_final=nan_list, theta2_norm_final=nan_list,
            step_us_median=None, step_us_p99=None, duration_s=0.0, steps=0,
        )  # fmt: skip
        metrics["acceptance"] = {"passed": False}
        return metrics
    result = run.result
    tracking = result.tracking()
    metrics.update({k: v for k, v in tracking.items() if k != "finite"})
    drive = result.drive_record
    ctrl = result.controller_record
    t = drive.column("t")
    error = ctrl.columns_matching("e")
    tau = drive.columns_matching("tau_cmd")
    late_torque = tau[t >= ACCEPT_TORQUE_AFTER_S]
    metrics["max_abs_error_rad"] = np.max(np.abs(error), axis=0).tolist() if len(error) else [math.nan] * n
    metrics["max_abs_torque_after_5s_nm"] = (
        np.max(np.abs(late_torque), axis=0).tolist() if len(late_torque) else [math.nan] * n
    )
    for name in ("theta1_norm", "theta2_norm"):
        norms = ctrl.columns_matching(name)
        metrics[f"{name}_max"] = np.max(norms, axis=0).tolist() if len(norms) else [math.nan] * n
        metrics[f"{name}_final"] = norms[-1].tolist() if len(norms) else [math.nan] * n
    if result.step_us:
        metrics["step_us_median"] = statistics.median(result.step_us)
        metrics["step_us_p99"] = percentile(result.step_us, 99)
    else:
        metrics["step_us_median"] = None  # not timed with quantize=True (the codec is in the loop)
        metrics["step_us_p99"] = None
    max_late_error = metrics["max_error_after_5s_rad"]
    max_late_torque = metrics["max_abs_torque_after_5s_nm"]
    limit = scenario.drive.torque_limit_nm
    error_ok = all(math.isfinite(v) and v <= ACCEPT_MAX_ERROR_RAD for v in max_late_error)
    torque_ok = all(math.isfinite(v) and v < limit for v in max_late_torque)
    metrics["acceptance"] = {
        "max_error_after_5s_le_0.05_rad": error_ok,
        "torque_below_limit_after_5s": torque_ok,
        "passed": bool(error_ok and torque_ok and not run.diverged),
    }
    return metrics


# ---- table --------------------------------------------------------------------------------------
TABLE_ROWS: tuple[tuple[str, str, str], ...] = (
    ("rms_error_0_5s_rad", "rms e, 0–5 s (rad)", "{:.4g}"),
    ("max_error_0_5s_rad", "max \\|e\\|, 0–5 s (rad)", "{:.4g}"),
    ("rms_error_rad", "rms e, 5 s–T (rad)", "{:.4g}"),
    ("max_error_after_5s_rad", "max \\|e\\|, 5 s–T (rad)", "{:.4g}"),
    ("max_abs_torque_after_1s_nm", "max \\|u\\| after 1 s (N·m)", "{:.4g}"),
    ("saturated_fraction", "time saturated (%)", "{:.2f}"),
    ("adaptive_parameter_count", "adaptive parameters", "{}"),
    ("step_us_median", "controller µs/step (median)", "{:.1f}"),
    ("diverged", "diverged (at s)", "{}"),
)


def _format_value(key: str, value: Any, fmt: str, metrics: dict[str, Any]) -> str:
    if key == "saturated_fraction" and isinstance(value, float) and math.isfinite(value):
        value = 100.0 * value
    if key == "diverged":
        return f"yes ({metrics['divergence_time_s']:.3f})" if value else "no"
    if value is None:
        return "–"
    if isinstance(value, list):
        return " / ".join("–" if v is None or not math.isfinite(v) else fmt.format(v) for v in value)
    if isinstance(value, float) and not math.isfinite(value):
        return "nan"
    return fmt.format(value)


def markdown_table(document: dict[str, Any]) -> str:
    """The comparison as a Markdown table (per-joint values as j1 / j2)."""
    names = [a for a in APPROXIMATORS if a in document]
    lines = [
        f"Scenario `{document['scenario']}`, {document['duration_s']:g} s, "
        f"quantize={'on' if document['quantize'] else 'off'}",
        "",
        "| metric | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key, label, fmt in TABLE_ROWS:
        cells = [_format_value(key, document[a].get(key), fmt, document[a]) for a in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---- the comparison -----------------------------------------------------------------------------
def compare(
    scenario: Scenario | str | Path,
    out_dir: str | Path,
    duration_s: float | None = None,
    quantize: bool = False,
    approximators: Sequence[str] = APPROXIMATORS,
) -> dict[str, Any]:
    """Run every approximator on ``scenario``, write figures, CSVs and metrics; return the metrics document.

    ``scenario`` is a :class:`Scenario` or a path to a scenario TOML (ScenarioError if unreadable).
    ``quantize`` passes every value through the drive protocol's fixed-point codec (default: exact).
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    if duration_s is not None:
        scenario = scenario.with_overrides(**{"timing.duration_s": float(duration_s)})
    unknown = [a for a in approximators if a not in APPROXIMATORS]
    if unknown:
        raise ScenarioError(f"approximators: expected a subset of {list(APPROXIMATORS)}, found {unknown}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, ApproximatorRun] = {}
    document: dict[str, Any] = {
        "format": FORMAT,
        "scenario": scenario.name,
        "scenario_file": scenario.source,
        "duration_s": scenario.timing.duration_s,
        "step_s": scenario.timing.step_s,
        "quantize": bool(quantize),
        "torque_limit_nm": scenario.drive.torque_limit_nm,
        "input_gain_scaling": scenario.controller.input_gain_scaling,
    }
    files: list[Path] = []
    limit = scenario.drive.torque_limit_nm
    for name in approximators:
        variant = scenario.with_overrides(**{"controller.approximator": name})
        run = _run_one(variant, quantize)
        runs[name] = run
        document[name] = _approximator_metrics(run, variant)
        if run.result is None:
            continue
        result = run.result
        files.append(result.drive_record.write_csv(out / f"drive_{name}.csv"))
        files.append(result.controller_record.write_csv(out / f"controller_{name}.csv"))
        drive, ctrl = result.drive_record, result.controller_record
        t = drive.column("t")
        theta1 = _theta_stack(result.theta1, scenario.n_joint)
        theta2 = _theta_stack(result.theta2, scenario.n_joint)
        theta_path = out / f"theta_{name}.npz"
        np.savez_compressed(theta_path, t=ctrl.column("t"), theta1=theta1, theta2=theta2)
        files.append(theta_path)
        label = f"{scenario.name}: {name}" + (" (diverged)" if run.diverged else "")
        files.append(
            plot_tracking(
                out / f"tracking_{name}.png",
                t,
                drive.columns_matching("q"),
                ctrl.columns_matching("q_d"),
                label,
            )
        )
        files.append(
            plot_torque(out / f"torque_{name}.png", t, drive.columns_matching("tau_cmd"), limit, label)
        )
        files.append(
            plot_theta(
                out / f"theta_{name}.png",
                ctrl.column("t"),
                theta1,
                theta2,
                norms=(name == "fuzzy"),
                title=label,
            )
        )
    errors = {
        name: (run.result.controller_record.column("t"), run.result.controller_record.columns_matching("e"))
        for name, run in runs.items()
        if run.result is not None
    }
    if errors:
        files.append(
            plot_error_compare(out / "error_compare.png", errors, f"{scenario.name}: tracking error")
        )
    document = finite_or_null(document)
    metrics_path = write_json(out / "metrics.json", document)
    table_path = out / "metrics.md"
    table_path.write_text(markdown_table(document))
    document["files"] = [str(p) for p in [metrics_path, table_path, *files]]
    return document


# ---- CLI ----------------------------------------------------------------------------------------
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``fjr compare SCENARIO [--out DIR] [--duration S] [--quantize]``."""
    parser = subparsers.add_parser(
        "compare",
        help="run BSS and the fuzzy baseline on one scenario; figures and a metrics table",
        description="Run the BSS controller and the 49-rule fuzzy baseline on SCENARIO (in process, "
        "identical gains), write the paper's figures as PNGs, metrics.json and metrics.md "
        "(docs/reproduction.md).",
    )
    parser.add_argument("scenario", help="scenario TOML file (e.g. scenarios/paper.toml)")
    parser.add_argument("--out", help="output folder (default: runs/compare-<scenario name>)")
    parser.add_argument("--duration", type=float, help="simulated seconds (overrides the scenario)")
    parser.add_argument(
        "--quantize",
        action="store_true",
        help="pass every value through the drive protocol's fixed-point codec (default: exact)",
    )
    parser.set_defaults(handler=cmd_compare)


def cmd_compare(args: argparse.Namespace) -> int:
    """Handler of ``fjr compare``: prints the Markdown table and the files written; 0 on success."""
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ScenarioError(f"--duration: expected a positive number of seconds, found {args.duration}")
    scenario = load_scenario(args.scenario)
    out_dir = Path(args.out) if args.out else Path("runs") / f"compare-{scenario.name}"
    document = compare(scenario, out_dir, duration_s=args.duration, quantize=args.quantize)
    table = markdown_table(document)
    try:
        from rich.console import Console
        from rich.markdown import Markdown

        Console().print(Markdown(table))
    except ImportError:  # rich is a dependency, but the table is plain Markdown anyway
        print(table)
    for path in document["files"]:
        print(path)
    return 0
