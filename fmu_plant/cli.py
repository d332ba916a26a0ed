"""``fjr fmu build|info|simulate`` (also ``python -m fmu_plant ...``).

``register(subparsers)`` adds the ``fmu`` command group to the ``fjr`` parser; every leaf sets
``handler=<function(args) -> int>``. User mistakes raise ``FmuPlantError`` subclasses, which the
``fjr`` entry point prints as one line.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fmu_plant.errors import FmuParameterError


def _name_value(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE but found {text!r}")
    return name.strip(), value.strip()


def register(subparsers: Any) -> Any:
    """Add the ``fmu`` command group (build, info, simulate) to an argparse subparsers object; returns
    the group's own subparsers (``fjr fmu check`` is added by the bridge, which knows scenarios)."""
    fmu = subparsers.add_parser("fmu", help="build, inspect and run the plant FMU",
                                description="The flexible-joint robot plant FMU (FJRPlant).")
    commands = fmu.add_subparsers(dest="fmu_command", required=True, metavar="SUBCOMMAND")

    build = commands.add_parser("build", help="compile and zip the FMU; prints its path last")
    build.add_argument("--force", action="store_true", help="rebuild even if the cached FMU is current")
    build.add_argument("--build-dir", type=Path, default=None,
                       help="cache folder (default $FJR_HIL_BUILD_DIR or ~/.cache/fjr-hil/fmu)")
    build.set_defaults(handler=cmd_build)

    info = commands.add_parser("info", help="list the FMU's variables with units and defaults")
    info.add_argument("--fmu", type=Path, default=None, help="FMU file (default: build/use the cached one)")
    info.set_defaults(handler=cmd_info)

    simulate = commands.add_parser("simulate", help="run the FMU open loop; write a CSV and a PNG")
    simulate.add_argument("--fmu", type=Path, default=None, help="FMU file (default: the cached build)")
    simulate.add_argument("--stop-time", type=float, default=5.0, help="seconds (default 5)")
    simulate.add_argument("--step", type=float, default=1e-3, help="communication step in s (default 1e-3)")
    simulate.add_argument("--out", type=Path, default=Path("runs/fmu-simulate"), help="output folder")
    simulate.add_argument("--param", action="append", type=_name_value, default=[], metavar="NAME=VALUE",
                          help="parameter, e.g. --param coupling=0 --param 'K[1]=300' (repeatable)")
    simulate.add_argument("--torque", action="append", type=_name_value, default=[], metavar="NAME=VALUE",
                          help="constant input, e.g. --torque 'tau[1]=10.9' (repeatable)")
    simulate.set_defaults(handler=cmd_simulate)
    return commands


def cmd_build(args: argparse.Namespace) -> int:
    from fmu_plant.build import build_fmu

    print(build_fmu(force=args.force, build_dir=args.build_dir))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from fmu_plant.build import default_fmu_path
    from fmu_plant.variables import model_table

    path = args.fmu or default_fmu_path()
    table = model_table()
    print(f"{table.model_identifier}  {path}")
    print(f"{'name':22s} {'vr':>3s} {'causality':10s} {'type':8s} {'start':>10s} {'unit':10s} description")
    for v in table.variables:
        start = "" if v.start is None else (str(v.start).lower() if v.type == "Boolean" else f"{v.start:g}")
        print(f"{v.name:22s} {v.value_reference:3d} {v.causality:10s} {v.type:8s} {start:>10s} {v.unit:10s} "
              f"{v.description}")
    return 0


def parse_values(pairs: list[tuple[str, str]], causality: str) -> dict[str, float | int | bool]:
    """Typed values for ``NAME=VALUE`` pairs naming variables of ``causality`` (else FmuParameterError)."""
    from fmu_plant.variables import model_table

    variables = model_table().by_name()
    allowed = [name for name, v in variables.items() if v.causality == causality]
    values: dict[str, float | int | bool] = {}
    for name, text in pairs:
        variable = variables.get(name)
        if variable is None or variable.causality != causality:
            raise FmuParameterError(f"unknown {causality} {name!r}; expected one of: {', '.join(allowed)}")
        try:
            if variable.type == "Real":
                values[name] = float(text)
            elif variable.type == "Integer":
                values[name] = int(text)
            else:
                lowered = text.lower()
                if lowered not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                values[name] = lowered in ("true", "1")
        except ValueError as exc:
            message = f"expected a {variable.type} value for {name} but found {text!r}"
            raise FmuParameterError(message) from exc
    return values


def cmd_simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from fmu_plant.fastio import DEFAULT_INPUTS, DEFAULT_OUTPUTS, open_plant

    if not args.stop_time > 0 or not args.step > 0:
        raise FmuParameterError(
            f"expected --stop-time > 0 and --step > 0 but found {args.stop_time} and {args.step}"
        )
    parameters = parse_values(args.param, "parameter")
    inputs = {name: 0.0 for name in DEFAULT_INPUTS} | parse_values(args.torque, "input")
    plant = open_plant(args.fmu, parameters=parameters)
    try:
        stepper = plant.stepper(inputs=list(inputs), outputs=DEFAULT_OUTPUTS)
        saturated_vrs = plant.references(["saturated[1]", "saturated[2]"], "Boolean")
        values = [float(v) for v in inputs.values()]
        stepper.set_inputs(values)
        n_steps = round(args.stop_time / args.step)
        rows = np.empty((n_steps + 1, 1 + len(DEFAULT_OUTPUTS) + 2))
        rows[0] = [0.0, *stepper.get_outputs(), *plant.fmu.getBoolean(saturated_vrs)]
        t = 0.0
        for k in range(1, n_steps + 1):
            outputs = stepper.step(t, args.step, values)
            t = k * args.step
            rows[k, 0] = t
            rows[k, 1:-2] = outputs
        rows[1:, -2:] = plant.fmu.getBoolean(saturated_vrs)  # inputs are constant
    finally:
        plant.close()

    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "fmu_simulate.csv"
    header = ",".join(["time", *DEFAULT_OUTPUTS, "saturated[1]", "saturated[2]"])
    np.savetxt(csv_path, rows, delimiter=",", header=header, comments="", fmt="%.17g")
    png_path = args.out / "fmu_simulate.png"
    _plot(rows, png_path, parameters, inputs)
    print(csv_path)
    print(png_path)
    return 0


def _plot(rows: Any, path: Path, parameters: dict, inputs: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = rows[:, 0]
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 8))
    for j in range(2):
        axes[0].plot(t, rows[:, 1 + j], label=f"q[{j + 1}]")
        axes[0].plot(t, rows[:, 5 + j], "--", label=f"qm[{j + 1}]")
        axes[1].plot(t, rows[:, 3 + j], label=f"qd[{j + 1}]")
        axes[2].plot(t, rows[:, 9 + j], label=f"tau_applied[{j + 1}]")
        axes[2].plot(t, rows[:, 11 + j], "--", label=f"tau_spring[{j + 1}]")
    axes[0].set_ylabel("angle (rad)")
    axes[1].set_ylabel("velocity (rad/s)")
    axes[2].set_ylabel("torque (N·m)")
    axes[2].set_xlabel("time (s)")
    for axis in axes:
        axis.grid(True)
        axis.legend(loc="upper right", fontsize="small")
    settings = ", ".join(f"{k}={v}" for k, v in {**parameters, **inputs}.items() if v) or "defaults"
    fig.suptitle(f"FJRPlant open loop ({settings})", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
