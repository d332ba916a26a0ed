"""``python -m bridge.hosts.drive_process``: the drive emulator as its own process (bridge.hosts.main)."""

import signal
import sys

# A stop request during the imports below (a second or so) is kept, not a KeyboardInterrupt
# traceback: the host then stops at its first check with its report written (bridge.hosts.main).
_early_signals: list[int] = []
for _signum in (signal.SIGINT, signal.SIGTERM):
    signal.signal(_signum, lambda signum, _frame: _early_signals.append(signum))

from bridge.hosts.main import main  # noqa: E402
from bridge.hosts.wiring import ROLE_DRIVE  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(ROLE_DRIVE, early_signals=_early_signals))
