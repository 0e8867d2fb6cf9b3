import sys
from pathlib import Path

# The tests import the helpers next to them (sitl_process, mavclient) by name.
sys.path.insert(0, str(Path(__file__).resolve().parent))
# ... and the flight harness the scripts share (scripts/flightlib.py).
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
