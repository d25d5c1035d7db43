"""Stacked locally hashed learning for point clouds: the pure core.

Arrays in, arrays out: spin images and grid features (:mod:`stacklsh.features`), random
hyperplane hashing (:mod:`stacklsh.hashing`), local learners per code (:mod:`stacklsh.local`),
spatial context for stacking (:mod:`stacklsh.context`) and the whole estimator
(:class:`StackedLSHClassifier`). Only :mod:`stacklsh.io` touches files.
"""

from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.io import load_model, read_cloud, save_model
from stacklsh.model import StackedLSHClassifier

__all__ = ["OAKLAND_CLASSES", "UNLABELLED", "StackedLSHClassifier", "load_model", "read_cloud", "save_model"]
__version__ = "0.1.0"
