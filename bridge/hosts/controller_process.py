"""``python -m bridge.hosts.controller_process``: the controller as its own process (bridge.hosts.main).

It needs the scenario only; point it at real drives with ``--transport socketcan --channel can0``.
"""

import sys

from bridge.hosts.main import main
from bridge.hosts.wiring import ROLE_CONTROLLER

if __name__ == "__main__":
    sys.exit(main(ROLE_CONTROLLER))
