"""Where the tests find their data: the LM-O models vendored in ``data/lmo`` (a clone alone runs the
suite), unless ``FCGF6D_SHARED`` names a shared folder laid out as ``<shared>/data/lmo/models``.

Four textured HOPE models (1, 2, 11, 16) are vendored in ``data/hope``; ``FCGF6D_SHARED`` may
point at another set. Real YCB-V negatives are vendored in ``data/real_ycbv``.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_SHARED_ENV = os.environ.get("FCGF6D_SHARED")
SHARED = Path(_SHARED_ENV) if _SHARED_ENV else REPO.parent / "shared"
LMO_DIR = SHARED / "data" / "lmo" if _SHARED_ENV else REPO / "data" / "lmo"
LMO_MODELS = LMO_DIR / "models"
HOPE_MODELS = SHARED / "data" / "hope" / "models" if _SHARED_ENV else REPO / "data" / "hope" / "models"
REAL_YCBV = REPO / "data" / "real_ycbv" / "test"
API_MD = REPO / "docs" / "API.md"
