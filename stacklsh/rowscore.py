"""One feature row standardised, hashed and scored by the linear learners, in compiled code.

Every fused path (the scores of wide feature rows, the scores of spin images the kernel never
writes out) goes through these functions, so a row gets the same code and the same scores
whichever path computed it.
"""

from __future__ import annotations

from stacklsh.arrays import dots_into
from stacklsh.hashing import row_code
from stacklsh.jit import njit


@njit(cache=True, nogil=True)
def scale_row(row, mean, inv_scale, x):
    """``x = (row - mean) * inv_scale`` in float32, the same operations as the model's
    standardisation of a whole array (no fastmath: the result must match it bit for bit)."""
    for j in range(row.shape[0]):
        x[j] = (row[j] - mean[j]) * inv_scale[j]


@njit(cache=True, nogil=True, fastmath=True)
def score_row(x, hyperplanes, learner_of_code, coef, intercept, extra_coef, scores, extra, i):
    """Scores of standardised row ``x`` by the learner of its code into ``scores[i]``, and its
    dot products with the rows of ``extra_coef`` into ``extra[i]``."""
    idx = learner_of_code[row_code(x, hyperplanes)]  # no hyperplanes: code 0
    w = coef[idx]
    dots_into(x, w, scores[i])
    for k in range(w.shape[0]):
        scores[i, k] += intercept[idx, k]
    dots_into(x, extra_coef, extra[i])
