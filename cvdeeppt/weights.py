"""Named, versioned Deep-PT weights shipped inside the package, loaded strictly and offline."""
from __future__ import annotations

import hashlib
import io
import os
import pickle
from importlib import resources
from pathlib import Path

import torch

from .model import DeepPT

__all__ = ["MODEL_CARDS", "WEIGHTS", "WeightsError", "load_pretrained", "weights_path"]

# name -> (file in cvdeeppt/weights/, sha256 of that file). Each model's card (MODEL_CARDS) states the
# same values.
WEIGHTS: dict[str, tuple[str, str]] = {
    "deeppt": ("deeppt.pt", "7ed567046ab3bb59b8b94c71a116eb05eb5bbba3eb8a34a7b96ebf2891f4bc0f"),
    "deeppt_fast": ("deeppt_fast.pt", "15c5fdcfbd53bfb79f4d795f70bb81760683eb67abf7b8fb249bad3df19fbc5c"),
}
MODEL_CARDS = {"deeppt": "MODEL_CARD.md", "deeppt_fast": "MODEL_CARD_deeppt_fast.md"}  # in cvdeeppt/weights/


class WeightsError(RuntimeError):
    """A weights file is missing, altered, truncated or of a different architecture."""


def weights_path(name: str = "deeppt"):
    """The packaged file of model ``name`` (a ``pathlib.Path``-like traversable).

    Raises :class:`~cvdeeppt.InputError` (a ``ValueError``) for a name that is not in :data:`WEIGHTS`.
    """
    if not isinstance(name, str) or name not in WEIGHTS:
        from .api import InputError  # here, not at the top: api imports this module

        raise InputError(f"name: expected one of {sorted(WEIGHTS)}, got {name!r}")
    return resources.files("cvdeeppt") / "weights" / WEIGHTS[name][0]


def _assembled(config: dict, state: dict) -> DeepPT:
    """``DeepPT(**config)`` holding ``state``'s tensors (CPU tensors: the module takes them, as float32).

    Made on the meta device and given its tensors: whatever the caller's torch defaults (a float64
    default dtype, a device context), it is float32 on the CPU, and no random initialisation draws from
    the caller's generator (which a copy of it and a restore would rewind for other threads).
    """
    with torch.device("meta"):
        model = DeepPT(**config)
    want = model.state_dict()  # each tensor as the module keeps it: float32, or its own integer type
    state = {k: v.to(torch.float32 if want[k].is_floating_point() else want[k].dtype) if k in want else v
             for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    left = [k for k, v in list(model.named_parameters()) + list(model.named_buffers()) if v.is_meta]
    if left:  # (strict=True covers the state dict's own keys only)
        raise ValueError(f"tensors missing from the state ({', '.join(left[:3])})")
    return model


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

    Raises
    ------
    WeightsError
        When the file cannot be read, its sha256 differs, or it is not a Deep-PT weights file (a
        truncated file, another network, any pickle that ``weights_only=True`` refuses). The model
        is first built on the ``meta`` device and compared with the file's tensors, so a foreign
        config cannot make it allocate more than the file holds.
    InputError
        For an unknown ``name``, a ``path`` that is not a path, a ``sha256`` that is not a hex digest.
    """
    from .api import InputError, _describe  # here, not at the top: api imports this module

    packaged = path is None
    if packaged:
        path = weights_path(name)
        sha256 = sha256 or WEIGHTS[name][1]
        what = f"packaged weights {name!r} ({path})"
    elif isinstance(path, (str, bytes)) or hasattr(path, "__fspath__") or hasattr(path, "read_bytes"):
        what = f"weights file {str(path) if hasattr(path, 'read_bytes') else os.fsdecode(path)!r}"
    else:
        raise InputError(f"path: expected a path (str or os.PathLike), got {_describe(path)}")
    if sha256 is not None and not (isinstance(sha256, str) and len(sha256) == 64
                                   and all(c in "0123456789abcdef" for c in sha256.lower())):
        raise InputError(f"sha256: expected a hex digest of 64 characters, got {_describe(sha256)}")
    try:
        data = path.read_bytes() if hasattr(path, "read_bytes") else Path(os.fsdecode(path)).read_bytes()
    except OSError as exc:
        raise WeightsError(f"{what}: cannot read it: {exc}") from None
    digest = hashlib.sha256(data).hexdigest()
    if sha256 is not None and digest != sha256.lower():
        altered = packaged and digest != WEIGHTS[name][1]  # (else the digest given names another file)
        raise WeightsError(f"{what}: sha256 of the file is {digest}, expected {sha256}; " + (
            "the file is altered or truncated (reinstall cvdeeppt)" if altered else "not the file that digest names"))
    try:
        try:
            blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, KeyError, EOFError):  # (torch's own text would suggest loading it
            # unsafely; a file that is no pickle at all reads as a KeyError of its first byte)
            raise ValueError("torch.load(weights_only=True) refuses it: it holds objects other than tensors and "
                             "plain containers, or it is no torch file at all") from None
        if not (isinstance(blob, dict) and "config" in blob and "state_dict" in blob):
            raise ValueError("expected a dict with 'config' and 'state_dict' (what python -m cvdeeppt.train "
                             f"writes), got {type(blob).__name__}" + (f" with keys {sorted(map(str, blob))[:5]}"
                                                                       if isinstance(blob, dict) else ""))
        config, state = blob["config"], blob["state_dict"]
        with torch.device("meta"):  # the architecture the config asks for, without allocating it
            expected = {k: tuple(v.shape) for k, v in DeepPT(**config).state_dict().items()}
        found = {k: tuple(v.shape) for k, v in state.items()}
        if found != expected:
            wrong = sorted(set(found) ^ set(expected)) or sorted(k for k in found if found[k] != expected[k])
            raise ValueError(f"tensors do not match the config {config} (first differences: {wrong[:3]})")
        bad = sorted(k for k, v in state.items() if torch.is_floating_point(v) and not torch.isfinite(v).all())
        if bad:  # (it would load, and then give status 0 and err 0 everywhere)
            raise ValueError(f"tensors hold NaN or infinite values ({', '.join(bad[:3])})")
        model = _assembled(config, state)
    except Exception as exc:  # noqa: BLE001 - anything the file does wrong: unpickling refused, keys, shapes
        raise WeightsError(f"{what} is not a Deep-PT weights file: {exc}") from None
    return model.eval()
