import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).parent))
os.environ.setdefault("RAY_AUTH_MODE", "token")
SHARED = ROOT.parent / "shared"
BRIGHTON = SHARED / "data" / "brighton_beach"
