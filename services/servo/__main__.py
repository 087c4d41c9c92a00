"""`python -m services.servo`: run the servo service (see services/servo/service.py)."""

from __future__ import annotations

import sys

from services.servo.service import main

if __name__ == "__main__":
    sys.exit(main())
