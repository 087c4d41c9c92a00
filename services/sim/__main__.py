"""`python -m services.sim`: run the sim service (see services/sim/service.py)."""

from __future__ import annotations

from services.cli import exit_fast
from services.sim.service import main

if __name__ == "__main__":
    exit_fast(main())
