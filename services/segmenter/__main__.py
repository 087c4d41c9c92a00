"""`python -m services.segmenter`: run the segmenter service (see services/segmenter/service.py)."""

from __future__ import annotations

from services.cli import exit_fast
from services.segmenter.service import main

if __name__ == "__main__":
    exit_fast(main())
