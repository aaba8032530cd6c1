import sys
from pathlib import Path

# The test helpers (scalar references, toy simulators) live beside the tests.
sys.path.insert(0, str(Path(__file__).parent))
