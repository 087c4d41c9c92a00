"""`python -m services.servo`: run the servo service (see services/servo/service.py)."""

from __future__ import annotations

from services.cli import exit_fast
from services.servo.service import main

if __name__ == "__main__":
    exit_fast(main())
