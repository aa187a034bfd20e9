"""The learned choice between the tracker's result and DIS dense flow's position, per point.

A logistic regression on per-point features (:data:`FEATURES`, computed by the tracker) gives the
probability that DIS's position is nearer the truth than the tracker's. Its coefficients are fitted on
generated pairs only (``python -m cvdeeppt.train.selector``) and shipped per packaged model as JSON,
checked by sha256 like the weights. The same command fits selectors for weights you trained
(``--weights``); :func:`read_selector` reads such a file and ``DeepTracker(..., selectors=...)`` uses it,
after checking that it was fitted for the weights it is given with.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from .weights import WeightsError

__all__ = ["FEATURES", "FINE_SELECTORS", "SELECTORS", "DisSelector", "load_selector", "read_selector"]

#: the features, in order (computed by ``DeepTracker._dis_features``; "tracker" is the tracker's result
#: before the DIS hypothesis, "DIS" the position DIS's forward flow gives, "neighbours" the median motion
#: of the point's ``neighbours`` nearest other found points; distances are the larger coordinate's, px)
FEATURES = (
    "ncc_gain",          # NCC of the point's win_size patch at DIS minus at the tracker's result
    "ncc_dis",           # NCC at DIS
    "logit_gain",        # the matcher's level-0 logit at DIS minus at the tracker's result
    "log_dis_fb",        # log1p of DIS's backward error at DIS's position
    "log_off_tracker",   # log1p of the tracker's motion's distance from the neighbours'
    "log_off_dis",       # log1p of DIS's motion's distance from the neighbours'
    "off_gain",          # the tracker's distance from the neighbours' motion minus DIS's (px)
    "found",             # the point's status (0 or 1)
    "score",             # its tracking score
    "log_apart",         # log1p of the distance between the tracker's result and DIS's position
)

# packaged model name -> (file in cvdeeppt/weights/, sha256 of that file); the model's card states both.
# SELECTORS judge DIS's preset MEDIUM, FINE_SELECTORS DIS at finest scale 0 (the tracker's dis_fine)
SELECTORS: dict[str, tuple[str, str]] = {
    "deeppt": ("dis_select_deeppt.json", "f5a13c1d29aae711936af6178741c5010a8dafe6e341afb74096cd39df873185"),
    "deeppt_fast": ("dis_select_deeppt_fast.json", "1fcc0c4165521a894536ca464bf216a937cf3e4eebc127d7cf205b9201230baf"),
}
FINE_SELECTORS: dict[str, tuple[str, str]] = {
    "deeppt": ("dis_select_fine_deeppt.json", "30192bb352e9a51fa9d46f04e93b0cd82ddb9c414b57f426157dddbc66d95908"),
    "deeppt_fast": ("dis_select_fine_deeppt_fast.json",
                    "4d0a552101fc5b225fd1d1f8ddc128be5cc2fa3e2ad1fa3f674c6c1fb0052b38"),
}


@dataclass(frozen=True, eq=False)
class DisSelector:
    """Standardised-feature logistic regression: ``p = sigmoid(((X - mean) / scale) @ coef + intercept)``."""

    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    provenance: dict = field(default_factory=dict)

    def probability(self, X: np.ndarray) -> np.ndarray:
        """``(n,)`` probability that DIS's position is the nearer, for features ``X`` (n, len(FEATURES))."""
        z = ((np.asarray(X, np.float64) - self.mean) / self.scale) @ self.coef + self.intercept
        return 1.0 / (1.0 + np.exp(-np.clip(z, -60.0, 60.0)))

    def to_json(self) -> str:
        """The file :func:`load_selector` reads (features by name, the provenance kept)."""
        return json.dumps({"features": list(FEATURES), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                           "coef": self.coef.tolist(), "intercept": float(self.intercept),
                           "provenance": self.provenance}, indent=1) + "\n"

    @classmethod
    def from_json(cls, text: str, source: str = "selector") -> "DisSelector":
        """Parse :meth:`to_json`'s text; :class:`~cvdeeppt.WeightsError` naming ``source`` when it is not one."""
        try:
            blob = json.loads(text)
            if blob["features"] != list(FEATURES):
                raise ValueError(f"features {blob['features']}, expected {list(FEATURES)}")
            arrays = [np.asarray(blob[k], np.float64) for k in ("mean", "scale", "coef")]
            intercept = float(blob["intercept"])
            if any(a.shape != (len(FEATURES),) for a in arrays):
                raise ValueError(f"mean, scale and coef must hold {len(FEATURES)} numbers each")
            if not all(np.isfinite(a).all() for a in arrays) or not math.isfinite(intercept) \
                    or (arrays[1] <= 0).any():
                raise ValueError("numbers must be finite and the scales positive")
        except (ValueError, KeyError, TypeError) as exc:
            raise WeightsError(f"{source}: not a DIS selector file: {exc}") from None
        return cls(*arrays, intercept, blob.get("provenance", {}))


def load_selector(name: str, fine: bool = False) -> DisSelector | None:
    """The packaged selector of model ``name`` (``fine``: the one for DIS at finest scale 0,
    :data:`FINE_SELECTORS`), sha256 checked; ``None`` where the model has none."""
    registry = FINE_SELECTORS if fine else SELECTORS
    if name not in registry:
        return None
    file, sha256 = registry[name]
    path = resources.files("cvdeeppt") / "weights" / file
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise WeightsError(f"selector {name!r}: cannot read {path}: {exc}") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != sha256:
        raise WeightsError(f"selector {name!r}: sha256 of {path} is {digest}, expected {sha256}; "
                           "the file is altered or truncated (reinstall cvdeeppt)")
    return DisSelector.from_json(data.decode("utf-8"), f"selector {name!r} ({path})")


def read_selector(path) -> DisSelector:
    """A selector file of your own (``python -m cvdeeppt.train.selector --weights ...`` writes one):
    :class:`~cvdeeppt.WeightsError` naming ``path`` when it cannot be read or is not a selector file. No
    sha256 is checked here; ``DeepTracker(..., selectors=...)`` checks the weights it was fitted for."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise WeightsError(f"selector {str(path)!r}: cannot read it: {exc}") from None
    return DisSelector.from_json(text, f"selector {str(path)!r}")
