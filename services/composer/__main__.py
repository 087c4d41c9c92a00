"""`python -m services.composer`: run the composer service (see services/composer/service.py)."""

from __future__ import annotations

from services.cli import exit_fast
from services.composer.service import main

if __name__ == "__main__":
    exit_fast(main())
