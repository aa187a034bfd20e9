"""compare: the benchmark of Deep-PT (``cvdeeppt``) against the trackers people use today.

``python -m compare`` runs every method on every dataset it is given (or on an embedded default
generated on the fly) and writes ``results.json``, ``report.md`` and PNG plots; see
``python -m compare --help``.
"""
from .benchmark import DatasetResult, evaluate, load_methods
from .methods import LK_PARAMS, METHOD_NAMES, get_method

__all__ = ["evaluate", "load_methods", "DatasetResult", "get_method", "LK_PARAMS", "METHOD_NAMES"]
