"""``python -m bridge.hosts.drive_process``: the drive emulator as its own process (bridge.hosts.main)."""

import sys

from bridge.hosts.main import main
from bridge.hosts.wiring import ROLE_DRIVE

if __name__ == "__main__":
    sys.exit(main(ROLE_DRIVE))
