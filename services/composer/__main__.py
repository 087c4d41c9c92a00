"""`python -m services.composer`: run the composer service (see services/composer/service.py)."""

from __future__ import annotations

import sys

from services.composer.service import main

if __name__ == "__main__":
    sys.exit(main())
