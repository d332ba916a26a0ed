"""Runs a scenario in a child interpreter for tests/test_plant_contract.py.

PythonFMU FMUs embed the interpreter that loads them: one per process is what a run does (the
drive host loads one plant), while the pytest process loading several different ones crashes in a
later garbage collection. So every test that instantiates a foreign FMU does it here, in a child.

Usage: ``python tests/foreign_child.py run|loop|loop-exact SCENARIO.json OUT``; ``run`` is
``run_scenario`` into the folder OUT (prints the exit code and message as JSON), ``loop`` /
``loop-exact`` is ``run_closed_loop(quantize=True / False)`` with the drive record written to OUT.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def main() -> None:
    mode, scenario_file, out = sys.argv[1:4]
    from bridge.scenario import Scenario

    scenario = Scenario.model_validate(json.loads(Path(scenario_file).read_text()))
    if mode == "run":
        from bridge.run import run_scenario

        outcome = run_scenario(scenario, Path(out), show_progress=False)
        print(json.dumps({"exit_code": outcome.exit_code, "message": outcome.message}), flush=True)
        # After an exception in a PythonFMU's doStep, the interpreter's final garbage collection
        # crashes on what the FMU binary left behind (SIGSEGV in 4 of 5 runs of the in-process
        # test, after every file and this line were written). The outcome is out: end here,
        # without that teardown.
        sys.stderr.flush()
        os._exit(0)
    from bridge.cycle.loop import run_closed_loop

    run_closed_loop(scenario, quantize=mode == "loop").drive_record.write_csv(Path(out))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # (the same teardown, as above)


if __name__ == "__main__":
    main()
