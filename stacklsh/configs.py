"""Named configurations of the estimator, one place for the trainer, the command and the fleet.

A method of the paper's Table 1 is one configuration of :class:`StackedLSHClassifier`
(:func:`model_for`; its parameters alone, :func:`params_for`, for a process that never imports
scikit-learn: a fleet's); :data:`TUNED` holds the settings chosen per feature set; three named
configurations pick what each part of the product runs:

- :data:`PAPER`: the paper's best row (stacked LSH-8 SVM over its 16 x 16 spin images).
- :data:`BEST`: the tuned batch model, what ``stacklsh train`` trains (compact features: the
  extended set without its 0.5 m spin image; the fine image fits the training street and
  carries worst to the rest of the city, docs/BENCHMARKS.md "Across the city").
- :data:`FLEET`: what a fresh fleet learns: the same configuration with 2 stacking folds, not
  5: online, a labelled row steps, in each code of its ball, the full learner and every fold
  learner but its own fold's (2 steps a code, not 5), so learning costs half as much, at the
  same accuracy (docs/BENCHMARKS.md, "Stacking folds online").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from stacklsh.classes import OAKLAND_TABLE
from stacklsh.stacked import StackedLSH

if TYPE_CHECKING:
    from stacklsh.model import StackedLSHClassifier

#: local learner and stacking of each method of Table 1 that is a configuration of the estimator
METHODS = {
    "majority": ("majority", False),
    "linear-svm-global": ("svm", False),
    "lsh-majority": ("majority", False),
    "lsh-knn": ("knn", False),
    "lsh-svm": ("svm", False),
    "stacked-lsh-knn": ("knn", True),
    "stacked-lsh-svm": ("svm", True),
}

#: Settings per feature set. With ~400 extended features a code's SVM needs 10x stronger
#: regularisation than with 256 spin-image cells; the final classifier reads the context
#: alone: given the point's own features too it fits Oakland's training street better and
#: the rest of the city worse (docs/BENCHMARKS.md, "Across the city").
#: The compact set's fits are bounded: its learners solve on at most 1,000 rows of a class
#: each (``learner_rows``), in at most 5 passes (``learner_passes``): Oakland's test cloud 0.981
#: and KITTI's held-out scan 0.762 as with every row and 30 passes, two KITTI scans learned in
#: 8 s instead of 49, 2M rows in 23 s. The paper's spin images, 256 of them under a 10x weaker
#: regularisation, need every row and pass (its LSH-4 row: 0.896 at 2,000 rows a class, 0.908 with all).
TUNED = {
    "paper": {"C": 0.01, "final_C": 1.0},
    "paper-z": {"C": 0.01, "final_C": 1.0},
    "extended": {"C": 0.001, "final_C": 0.01},
    "compact": {"C": 0.001, "final_C": 0.01, "learner_rows": 1_000, "learner_passes": 5},  # the extended set's: same structure, fewer features
}


def params_for(method: str, bits: int, features: str, **overrides) -> dict:
    """The estimator parameters (every one, as ``get_params`` gives them) of a Table 1
    ``method`` with ``bits`` hash bits over feature set ``features``, for Oakland's five
    classes unless ``class_table`` says otherwise.

    Examples
    --------
    >>> params_for("stacked-lsh-knn", 9, "paper")["local"]
    'knn'
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: expected one of {', '.join(METHODS)}")
    if features not in TUNED:
        raise ValueError(f"unknown feature set {features!r}: expected one of {', '.join(TUNED)}")
    local, stacked = METHODS[method]
    params = dict(bits=bits, local=local, features=features, stacked=stacked, class_table=OAKLAND_TABLE.to_doc(), **TUNED[features])
    params.update(overrides)
    return StackedLSH(**params).params()


def model_for(method: str, bits: int, features: str, **overrides) -> StackedLSHClassifier:
    """The estimator of :func:`params_for`.

    Examples
    --------
    >>> model_for("stacked-lsh-knn", 9, "paper").get_params()["local"]
    'knn'
    """
    from stacklsh.model import StackedLSHClassifier  # scikit-learn: only where an estimator is made

    return StackedLSHClassifier(**params_for(method, bits, features, **overrides))


@dataclass(frozen=True)
class Config:
    """A named configuration: a method of Table 1, its hash bits, its feature set, its
    stacking folds and its Hamming radius (the ball of codes whose rows a code's learners
    learn)."""

    method: str
    bits: int
    features: str
    folds: int = 5
    hamming_radius: int = 1

    def params(self, **overrides) -> dict:
        """The estimator parameters of this configuration (``overrides``: any of them)."""
        return params_for(self.method, self.bits, self.features, **{"folds": self.folds, "hamming_radius": self.hamming_radius, **overrides})

    def estimator(self, **overrides) -> StackedLSHClassifier:
        """A fresh estimator of this configuration (``overrides``: any estimator parameter)."""
        return model_for(self.method, self.bits, self.features, **{"folds": self.folds, "hamming_radius": self.hamming_radius, **overrides})


#: the paper's best row of Table 1
PAPER = Config("stacked-lsh-svm", 8, "paper")
#: the tuned batch model (``stacklsh train oakland``)
#: (Hamming radius 2: each code's learners learn the rows of its 37 nearest codes, not 9; in
#: batch, on every sensor measured, more accurate, on Oakland, SemanticKITTI and airborne
#: LiDAR HD alike, for a fit some 30% longer: docs/BENCHMARKS.md)
BEST = Config("stacked-lsh-svm", 8, "compact", hamming_radius=2)
#: what a fresh fleet learns (``stacklsh up``)
FLEET = Config("stacked-lsh-svm", 8, "compact", folds=2)

#: the named configurations by name
CONFIGS = {"paper": PAPER, "best": BEST, "fleet": FLEET}
