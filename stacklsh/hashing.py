"""Random-hyperplane locality sensitive hashing (the paper's section 4.1.1).

``bits`` Gaussian hyperplanes through the origin of the (standardised, hence centred) feature
space; bit j of a point's code is 1 when its dot product with hyperplane j is positive. Codes
are plain integers in ``[0, 2**bits)``. A Hamming ball of radius h around a code is every code
that differs from it in at most h bits: a training point is sent to all of them.
"""

from __future__ import annotations

from itertools import combinations
from math import comb

import numpy as np

from stacklsh.arrays import dot_four, dot_one
from stacklsh.jit import njit, prange

MAX_BITS = 16


def make_hyperplanes(n_features: int, bits: int, seed: int = 0) -> np.ndarray:
    """``bits`` seeded random hyperplanes (normals), float32 of shape (bits, n_features).

    Prefix-stable: the hyperplanes for ``bits`` are the first ``bits`` rows of those for any
    larger ``bits`` (the same seed and width), so a code under the first b hyperplanes is the
    low b bits of the code under more of them (what :func:`held_out_information_gain` reads).

    Examples
    --------
    >>> make_hyperplanes(256, 8, seed=1).shape
    (8, 256)
    >>> bool((make_hyperplanes(16, 12, seed=1)[:5] == make_hyperplanes(16, 5, seed=1)).all())
    True
    """
    if not 1 <= bits <= MAX_BITS:
        raise ValueError(f"bits must be in [1, {MAX_BITS}], got {bits}")
    rng = np.random.default_rng(seed)
    return rng.standard_normal((bits, n_features)).astype(np.float32)


@njit(cache=True, nogil=True, fastmath=True)
def row_code(x, hyperplanes):
    """The code of one standardised row: bit j set where its dot product with hyperplane j is
    positive. Every path that hashes (fitting, online rows, fused inference) goes through this
    one function, so a row gets the same code whichever path computed it."""
    code = 0
    b, bits = 0, hyperplanes.shape[0]
    while b + 4 <= bits:
        s0, s1, s2, s3 = dot_four(x, hyperplanes, b)
        code |= (int(s0 > 0) << b) | (int(s1 > 0) << (b + 1)) | (int(s2 > 0) << (b + 2)) | (int(s3 > 0) << (b + 3))
        b += 4
    while b < bits:
        code |= int(dot_one(x, hyperplanes, b) > 0) << b
        b += 1
    return code


@njit(cache=True, parallel=True, nogil=True)
def _codes_kernel(X, hyperplanes):
    out = np.empty(X.shape[0], dtype=np.int64)
    for i in prange(X.shape[0]):
        out[i] = row_code(X[i], hyperplanes)
    return out


def hash_codes(X: np.ndarray, hyperplanes: np.ndarray) -> np.ndarray:
    """The integer code of every row of ``X``.

    Examples
    --------
    >>> planes = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    >>> hash_codes(np.array([[1.0, -1.0], [-1.0, 1.0], [2.0, 3.0]]), planes).tolist()
    [1, 2, 3]
    """
    X = np.ascontiguousarray(X, dtype=np.float32)
    return _codes_kernel(X, np.ascontiguousarray(hyperplanes, dtype=np.float32))


def code_order(codes: np.ndarray) -> np.ndarray:
    """``np.argsort(codes, kind="stable")``, faster: codes of at most 16 bits (:data:`MAX_BITS`)
    sort as uint16, by radix, 3 to 6 times faster than int64's merge sort.

    >>> code_order(np.array([3, 1, 3, 0])).tolist()
    [3, 1, 0, 2]
    """
    codes = np.asarray(codes)
    if len(codes) and 0 <= codes.min() and codes.max() < 1 << 16:
        codes = codes.astype(np.uint16)
    return np.argsort(codes, kind="stable")


def ball_masks(bits: int, radius: int) -> np.ndarray:
    """XOR masks of the Hamming ball: every ``bits``-bit mask with at most ``radius`` ones.

    ``code ^ ball_masks(bits, radius)`` lists the ball around ``code``, the code itself first.

    Examples
    --------
    >>> ball_masks(3, 1).tolist()
    [0, 1, 2, 4]
    """
    if radius < 0 or radius > bits:
        raise ValueError(f"hamming radius must be in [0, bits={bits}], got {radius}")
    masks = [0]
    for r in range(1, radius + 1):
        for ones in combinations(range(bits), r):
            masks.append(sum(1 << j for j in ones))
    return np.array(masks, dtype=np.int64)


def ball_size(bits: int, radius: int) -> int:
    """Number of codes within Hamming distance ``radius``: sum of C(bits, i) for i <= radius.

    Examples
    --------
    >>> ball_size(8, 1), ball_size(4, 2)
    (9, 11)
    """
    return sum(comb(bits, r) for r in range(radius + 1))


def information_gain(codes: np.ndarray, labels: np.ndarray, n_classes: int) -> float:
    """Information gain (bits) of splitting labelled points by code: H(labels) - H(labels | code).

    The paper's future work: choose b and h by the information gain of the split they make.

    Examples
    --------
    >>> information_gain(np.array([0, 0, 1, 1]), np.array([0, 0, 1, 1]), 2)
    1.0
    """
    labels = np.asarray(labels, dtype=np.int64)

    def entropy(counts):
        p = counts[counts > 0] / counts.sum()
        return float(-(p * np.log2(p)).sum())

    total = entropy(np.bincount(labels, minlength=n_classes).astype(float))
    uniq, inverse = np.unique(codes, return_inverse=True)
    table = np.zeros((len(uniq), n_classes))
    np.add.at(table, (inverse, labels), 1)
    sizes = table.sum(axis=1)
    conditional = sum(sizes[i] / sizes.sum() * entropy(table[i]) for i in range(len(uniq)))
    return float(total - conditional)


def _flip_bit(table: np.ndarray, bit: int) -> np.ndarray:
    """``table`` (folds x codes x classes) with codes c and c ^ (1 << bit) swapped."""
    k, n, c = table.shape
    return table.reshape(k, n >> (bit + 1), 2, 1 << bit, c)[:, :, ::-1].reshape(k, n, c)


def held_out_information_gain(codes, labels, folds, candidates, *, n_classes=None, n_folds=None, alpha=1.0, return_stderr=False):
    """Out-of-fold information gain (bits) of each code shape (b, h) of ``candidates``.

    ``codes`` are the rows' codes under the hyperplanes of the largest b among the
    candidates; a row's code under the first b of them is its low b bits (hyperplanes are
    prefix-stable, :func:`make_hyperplanes`). For a shape (b, h), the rows of each stacking
    fold are labelled by the class counts of the *other* folds' rows in the Hamming ball of
    radius h around their code (the rows its local learner would learn from), smoothed
    additively (``alpha`` per class, Laplace for 1). The gain is H(labels) minus the mean
    cross-entropy, in bits, of the held-out labels under those distributions. Unlike the
    in-sample gain (:func:`information_gain`), which only grows with b, this one falls once
    the cells grow too small to be estimated from the other folds.

    ``folds``: fold indices 0 .. n_folds - 1 (rows of no fold, < 0, are not allowed).
    The same per candidate H(labels), so the order of the gains is that of the
    cross-entropies. Counts per fold, code and class are pooled over the ball one bit at a
    time: O(b h 2**b folds classes) per shape, a fraction of a second for 12 bits.

    ``return_stderr``: also return the standard error of each gain, the standard deviation
    (n - 1 in the denominator) of the rows' held-out log-losses (bits; the gain is H(labels)
    minus their mean) over sqrt(n), what the one-standard-error rule reads
    (:func:`one_standard_error_choice`). Read from the same counts, at no extra pass over
    the rows.

    Examples
    --------
    >>> codes = np.array([0, 1, 2, 3] * 50)
    >>> labels = codes & 1  # bit 0 is the class, bit 1 noise
    >>> folds = np.arange(200) % 5
    >>> gains = held_out_information_gain(codes, labels, folds, [(0, 0), (1, 0), (2, 0), (2, 1)])
    >>> [round(float(g), 2) for g in gains]  # the noise bit costs a little, a ball that reaches the other class a lot
    [0.0, 0.98, 0.97, 0.41]
    >>> labels[::7] ^= 1  # one label in seven wrong: the rows' losses now spread
    >>> gains, stderr = held_out_information_gain(codes, labels, folds, [(0, 0), (1, 0), (2, 0), (2, 1)], return_stderr=True)
    >>> [round(float(g), 2) + 0 for g in gains], [round(float(s), 2) for s in stderr]
    ([0.0, 0.4, 0.39, 0.2], [0.0, 0.06, 0.06, 0.02])
    """
    codes = np.asarray(codes, np.int64)
    labels = np.asarray(labels, np.int64)
    folds = np.asarray(folds, np.int64)
    n = len(labels)
    if codes.shape != (n,) or folds.shape != (n,):
        raise ValueError(f"codes, labels and folds must be 1-d of one length, got {codes.shape}, {labels.shape}, {folds.shape}")
    if n == 0:
        raise ValueError("no labelled row to measure an information gain on")
    n_classes = int(labels.max()) + 1 if n_classes is None else int(n_classes)
    n_folds = int(folds.max()) + 1 if n_folds is None else int(n_folds)
    if labels.min() < 0 or labels.max() >= n_classes:
        raise ValueError(f"labels must be in 0..{n_classes - 1}")
    if folds.min() < 0 or folds.max() >= n_folds:
        raise ValueError(f"folds must be in 0..{n_folds - 1}")
    if not alpha > 0:
        raise ValueError(f"alpha must be > 0, got {alpha!r}")
    candidates = [(int(b), int(h)) for b, h in candidates]
    for b, h in candidates:
        if not 0 <= b <= MAX_BITS or not 0 <= h <= b:
            raise ValueError(f"a candidate (bits, radius) must have 0 <= radius <= bits <= {MAX_BITS}, got {(b, h)}")
    if codes.min() < 0 or (candidates and codes.max() >= 1 << max(b for b, _ in candidates)):
        raise ValueError("codes must be non-negative and fit the largest bits of the candidates")
    prior = np.bincount(labels, minlength=n_classes) / n
    entropy = float(-(prior[prior > 0] * np.log2(prior[prior > 0])).sum())
    gains = np.empty(len(candidates))
    stderr = np.empty(len(candidates))
    for b in sorted({b for b, _ in candidates}):
        size = 1 << b
        own = np.bincount((folds * size + (codes & (size - 1))) * n_classes + labels, minlength=n_folds * size * n_classes)
        own = own.reshape(n_folds, size, n_classes).astype(np.float64)
        wanted = {h: i for i, (bb, h) in enumerate(candidates) if bb == b}
        top = max(wanted)
        # shells[w]: the counts of the codes at distance exactly w, over the bits seen so far
        shells = [own] + [np.zeros_like(own) for _ in range(top)]
        for bit in range(b):
            for w in range(top, 0, -1):
                shells[w] = shells[w] + _flip_bit(shells[w - 1], bit)
        ball = np.zeros_like(own)
        for h in range(top + 1):
            ball += shells[h]
            if h not in wanted:
                continue
            other = ball.sum(axis=0, keepdims=True) - ball  # each fold's ball, counted from the other folds
            log_p = np.log2(other + alpha) - np.log2(other.sum(axis=2, keepdims=True) + alpha * n_classes)
            cross_entropy = -float((own * log_p).sum()) / n
            # the rows' losses are -log_p of their (fold, code, class), own[...] rows each
            spread = float((own * (log_p + cross_entropy) ** 2).sum()) / (n - 1) if n > 1 else 0.0
            for i, (bb, hh) in enumerate(candidates):
                if (bb, hh) == (b, h):
                    gains[i] = entropy - cross_entropy
                    stderr[i] = np.sqrt(spread / n)
    return (gains, stderr) if return_stderr else gains


def one_standard_error_choice(gains, stderr) -> tuple[int, int]:
    """The one-standard-error rule (Breiman et al., *Classification and Regression Trees*):
    ``(best, chosen)``, the indices of the highest of ``gains`` (the first on a tie) and of
    the first candidate whose gain is within one standard error of it,
    ``gains[i] >= gains[best] - stderr[best]``. Candidates come simplest first, so the
    chosen one is the simplest that the best does not beat by more than its noise.

    Examples
    --------
    >>> one_standard_error_choice([0.50, 0.70, 0.78, 0.80], [0.01, 0.01, 0.01, 0.03])
    (3, 2)
    >>> one_standard_error_choice([0.5, 0.9, 0.8], [0.0, 0.0, 0.0])  # no noise: the best
    (1, 1)
    """
    gains = np.asarray(gains, np.float64)
    stderr = np.asarray(stderr, np.float64)
    if gains.ndim != 1 or gains.shape != stderr.shape or len(gains) == 0:
        raise ValueError(f"gains and stderr must be 1-d of one non-zero length, got {gains.shape}, {stderr.shape}")
    if not (np.isfinite(gains).all() and np.isfinite(stderr).all() and (stderr >= 0).all()):
        raise ValueError("gains must be finite and standard errors finite and >= 0")
    best = int(np.argmax(gains))
    # a hair of slack so that the best itself (and exact ties) always pass
    chosen = int(np.argmax(gains >= gains[best] - stderr[best] - 1e-12))
    return best, chosen


# -- the code shape chosen from the training rows ("auto") -------------------------------------
#: the value of ``bits`` or ``hamming_radius`` that has it chosen from the training rows
AUTO = "auto"
#: the bits ``bits="auto"`` chooses among
AUTO_BITS = tuple(range(2, 13))
#: the largest radius ``hamming_radius="auto"`` tries (never above the bits)
AUTO_MAX_RADIUS = 3
#: how "auto" picks among the candidates' held-out gains (:func:`one_standard_error_choice`)
AUTO_RULE = "one standard error"


def code_shape_candidates(bits, hamming_radius) -> list[tuple[int, int]]:
    """The (bits, radius) pairs that ``bits`` and ``hamming_radius`` (each an int or
    ``"auto"``) leave to choose among, fewer bits first, then smaller radii: b over
    :data:`AUTO_BITS` when ``bits`` is "auto", h over 0 .. min(3, b) when the radius is.

    Examples
    --------
    >>> code_shape_candidates(2, "auto")
    [(2, 0), (2, 1), (2, 2)]
    >>> len(code_shape_candidates("auto", 1)), code_shape_candidates("auto", "auto")[-1]
    (11, (12, 3))
    """
    out = []
    for b in AUTO_BITS if bits == AUTO else (int(bits),):
        for h in range(min(AUTO_MAX_RADIUS, b) + 1) if hamming_radius == AUTO else (int(hamming_radius),):
            out.append((b, h))
    return out


def choose_code_shape(X, y, folds, bits, hamming_radius, *, seed: int, n_classes: int, n_folds: int) -> tuple[tuple[int, int], list[dict]]:
    """The code shape (b, h) that ``bits`` and ``hamming_radius`` (an int or "auto" each)
    choose from labelled, standardised training rows ``X``, their classes ``y`` and
    stacking ``folds``, and the table of the choice.

    The rows are hashed once, by the ``seed``'s hyperplanes of the largest candidate b
    (:func:`make_hyperplanes` is prefix-stable); every candidate of
    :func:`code_shape_candidates` is scored by :func:`held_out_information_gain` (over at
    least ``n_classes`` classes and ``n_folds`` folds) and :func:`one_standard_error_choice`
    takes the simplest (fewest bits, then the smallest radius) within one standard error of
    the best gain. The table has one map a candidate, ``{"bits", "hamming_radius",
    "gain_bits", "stderr_bits", "best", "chosen"}``, fewer bits first.
    """
    candidates = code_shape_candidates(bits, hamming_radius)
    X, y = np.asarray(X, np.float32), np.asarray(y, np.int64)
    if len(y) == 0:
        raise ValueError("bits or hamming_radius 'auto' is chosen from labelled rows: there are none")
    top = max(b for b, _ in candidates)
    planes = make_hyperplanes(X.shape[1], max(top, 1), seed)[:top]
    codes = hash_codes(X, planes) if top else np.zeros(len(y), np.int64)
    gains, stderr = held_out_information_gain(codes, y, folds, candidates, n_classes=max(n_classes, int(y.max()) + 1), n_folds=n_folds, return_stderr=True)
    best, chosen = one_standard_error_choice(gains, stderr)  # candidates come fewer bits first, then smaller radii
    table = [
        {"bits": b, "hamming_radius": h, "gain_bits": float(g), "stderr_bits": float(e), "best": i == best, "chosen": i == chosen}
        for i, ((b, h), g, e) in enumerate(zip(candidates, gains, stderr, strict=True))
    ]
    return candidates[chosen], table
