"""Stacked locally hashed learning for point clouds: the pure core.

Arrays in, arrays out: spin images and grid features (:mod:`stacklsh.features`), random
hyperplane hashing (:mod:`stacklsh.hashing`), local learners per code (:mod:`stacklsh.local`),
spatial context for stacking (:mod:`stacklsh.context`) and the whole estimator
(:class:`~stacklsh.stacked.StackedLSH`; :class:`~stacklsh.model.StackedLSHClassifier` with
scikit-learn's bases). Only :mod:`stacklsh.io` touches files;
:mod:`stacklsh.codec` encodes what is sent or stored.
"""

from importlib import import_module

from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED

__all__ = ["OAKLAND_CLASSES", "UNLABELLED", "StackedLSH", "StackedLSHClassifier", "load_model", "read_cloud", "save_model"]
__version__ = "0.1.0"

# the rest on first use (PEP 562): the estimators import scikit-learn's bases (0.7 s), which a
# process that only labels never needs, and the models the kernels (numba), which a process
# that only reads files or parses the command line never needs
_LAZY = {"StackedLSH": "stacklsh.stacked", "StackedLSHClassifier": "stacklsh.model", "load_model": "stacklsh.snapshot",
         "save_model": "stacklsh.snapshot", "read_cloud": "stacklsh.io"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'stacklsh' has no attribute {name!r}")
