import sys
from pathlib import Path

# tests/harness.py is a helper module shared by the integration tests.
sys.path.insert(0, str(Path(__file__).resolve().parent))
