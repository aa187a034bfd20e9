"""Named, versioned Deep-PT weights shipped inside the package, loaded strictly and offline."""
from __future__ import annotations

import hashlib
from importlib import resources

import torch

from .model import DeepPT

__all__ = ["WEIGHTS", "WeightsError", "load_pretrained", "weights_path"]

# name -> (file in cvdeeppt/weights/, sha256 of that file). MODEL_CARD.md states the same values.
WEIGHTS: dict[str, tuple[str, str]] = {
    "deeppt": ("deeppt.pt", "920000bea5f5e1cfd4811ea4f23b83078eed348d049866d1c883653891715c89"),
}


class WeightsError(RuntimeError):
    """A weights file is missing, altered, truncated or of a different architecture."""


def weights_path(name: str = "deeppt"):
    """The packaged file of model ``name`` (a ``pathlib.Path``-like traversable)."""
    if name not in WEIGHTS:
        raise ValueError(f"model: expected one of {sorted(WEIGHTS)}, got {name!r}")
    return resources.files("cvdeeppt") / "weights" / WEIGHTS[name][0]


def load_pretrained(name: str = "deeppt", path=None, sha256: str | None = None) -> DeepPT:
    """Load packaged weights (or ``path``), check the sha256, build the model strictly, in eval mode.

    Parameters
    ----------
    name : str
        A key of :data:`WEIGHTS`.
    path : path-like, optional
        Load this file instead of the packaged one (then ``sha256`` is checked if given).
    sha256 : str, optional
        Expected digest; defaults to the registered one for packaged weights.
    """
    if path is None:
        path = weights_path(name)
        sha256 = sha256 or WEIGHTS[name][1]
    try:
        data = path.read_bytes() if hasattr(path, "read_bytes") else open(path, "rb").read()
    except OSError as exc:
        raise WeightsError(f"weights {name!r}: cannot read {path}: {exc}") from None
    digest = hashlib.sha256(data).hexdigest()
    if sha256 is not None and digest != sha256:
        raise WeightsError(f"weights {name!r}: sha256 of {path} is {digest}, expected {sha256}; "
                           "the file is altered or truncated (reinstall cvdeeppt)")
    import io

    try:
        blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        model = DeepPT(**blob["config"])
        model.load_state_dict(blob["state_dict"], strict=True)
    except Exception as exc:  # unpickling refused, wrong keys or shapes
        raise WeightsError(f"weights {name!r}: {path} is not a Deep-PT weights file: {exc}") from None
    return model.eval()
