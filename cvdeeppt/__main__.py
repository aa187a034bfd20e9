"""``python -m cvdeeppt track INPUT ...``: see :mod:`cvdeeppt.cli`."""
import sys

from .cli import main

__all__: list = []

if __name__ == "__main__":
    sys.exit(main())
