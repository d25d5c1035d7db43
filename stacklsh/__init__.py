"""Stacked locally hashed learning for point clouds: the pure core.

Arrays in, arrays out: spin images and grid features (:mod:`stacklsh.features`), random
hyperplane hashing (:mod:`stacklsh.hashing`), local learners per code (:mod:`stacklsh.local`),
spatial context for stacking (:mod:`stacklsh.context`) and the whole estimator
(:class:`~stacklsh.stacked.StackedLSH`; :class:`~stacklsh.model.StackedLSHClassifier` with
scikit-learn's bases). Only :mod:`stacklsh.io` touches files;
:mod:`stacklsh.codec` encodes what is sent or stored.
"""

from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.io import read_cloud
from stacklsh.snapshot import load_model, save_model

__all__ = ["OAKLAND_CLASSES", "UNLABELLED", "StackedLSH", "StackedLSHClassifier", "load_model", "read_cloud", "save_model"]
__version__ = "0.1.0"


def __getattr__(name):
    # the estimators on first use: scikit-learn's bases cost 0.7 s to import, and a process
    # that only labels needs neither (PEP 562)
    if name == "StackedLSH":
        from stacklsh.stacked import StackedLSH

        return StackedLSH
    if name == "StackedLSHClassifier":
        from stacklsh.model import StackedLSHClassifier

        return StackedLSHClassifier
    raise AttributeError(f"module 'stacklsh' has no attribute {name!r}")
