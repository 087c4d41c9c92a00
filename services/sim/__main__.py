"""`python -m services.sim`: run the sim service (see services/sim/service.py)."""

from __future__ import annotations

import sys

from services.sim.service import main

if __name__ == "__main__":
    sys.exit(main())
