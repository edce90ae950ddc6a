import sys
from pathlib import Path

# The executor tests share a stand-in env (fake_env.py); worker processes unpickle it, so it is importable.
sys.path.insert(0, str(Path(__file__).parent))
