"""Stacked locally hashed learning for point clouds: the pure core.

Arrays in, arrays out: spin images and grid features (:mod:`stacklsh.features`), random
hyperplane hashing (:mod:`stacklsh.hashing`), local learners per code (:mod:`stacklsh.local`),
spatial context for stacking (:mod:`stacklsh.context`) and the whole estimator
(:class:`StackedLSHClassifier`). Only :mod:`stacklsh.io` touches files;
:mod:`stacklsh.codec` encodes what is sent or stored.
"""

from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.io import read_cloud
from stacklsh.model import StackedLSHClassifier
from stacklsh.snapshot import load_model, save_model

__all__ = ["OAKLAND_CLASSES", "UNLABELLED", "StackedLSHClassifier", "load_model", "read_cloud", "save_model"]
__version__ = "0.1.0"
