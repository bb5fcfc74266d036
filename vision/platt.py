"""The Platt sigmoid that calibrates a binary classifier's score, evaluated as scikit-learn evaluates it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PlattSigmoid"]


@dataclass(frozen=True)
class PlattSigmoid:
    """``p1 = expit(-(a * score + b))``: ``_SigmoidCalibration`` of ``CalibratedClassifierCV``."""

    a: float
    b: float

    def proba(self, score: np.ndarray) -> np.ndarray:
        """(n, 2) probabilities of classes_[0] and classes_[1] from the uncalibrated scores (float64), in
        ``_CalibratedClassifier.predict_proba``'s steps: class 1 from the sigmoid, class 0 as 1 - p1."""
        from scipy.special import expit

        proba = np.zeros((len(score), 2))
        proba[:, 1] = expit(-(self.a * score + self.b))
        proba[:, 0] = 1.0 - proba[:, 1]
        return proba
