"""``python -m bridge.hosts.controller_process``: the controller as its own process (bridge.hosts.main).

It needs the scenario only; point it at real drives with ``--transport socketcan --channel can0``.
"""

import signal
import sys

# A stop request during the imports below is kept and acted on (see bridge.hosts.drive_process).
_early_signals: list[int] = []
for _signum in (signal.SIGINT, signal.SIGTERM):
    signal.signal(_signum, lambda signum, _frame: _early_signals.append(signum))

from bridge.hosts.main import main  # noqa: E402
from bridge.hosts.wiring import ROLE_CONTROLLER  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(ROLE_CONTROLLER, early_signals=_early_signals))
