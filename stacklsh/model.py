"""The whole method as a scikit-learn estimator: :class:`StackedLSHClassifier`.

It is :class:`stacklsh.stacked.StackedLSH` with scikit-learn's bases: ``get_params`` and
``set_params``, ``clone``, ``score``, its ``repr`` and the estimator checks. A process that only
labels loads a :class:`~stacklsh.stacked.StackedLSH` (``load_model(..., estimator=False)``)
and never imports scikit-learn.
"""

from __future__ import annotations

from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted

from stacklsh.stacked import StackedLSH

__all__ = ["StackedLSHClassifier"]


class StackedLSHClassifier(StackedLSH, ClassifierMixin, BaseEstimator):
    __doc__ = StackedLSH.__doc__

    def _check_fitted(self) -> None:
        check_is_fitted(self)
