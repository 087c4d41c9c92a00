"""`python -m services.segmenter`: run the segmenter service (see services/segmenter/service.py)."""

from __future__ import annotations

import sys

from services.segmenter.service import main

if __name__ == "__main__":
    sys.exit(main())
