import sys
from pathlib import Path

# the toy stage package helper sits beside these tests
sys.path.insert(0, str(Path(__file__).resolve().parent))
