"""``python -m pipeline <command>``: the same as ``pipeline/run.py``."""
import sys

from .runner.cli import main

sys.exit(main())
