"""A replay sample of the rows a learner has learned: what keeps an online learner from
forgetting one place while it learns the next.

An online learner's SGD steps follow the rows it is given now. A fleet that knew Oakland and
then drives a new city for long learns only that city's rows, and its weights drift to them:
ten passes over one KITTI scan cost Oakland's test cloud 0.025 of accuracy (docs/BENCHMARKS.md,
"Oakland, then a new city"). So the code learners keep an even sample of every row they have
learned (:class:`ReplaySample`, reservoir sampling: each row of the whole past has the same
chance to be in it, whatever came first), and with each batch of new rows they learn a share
of that many rows drawn from the sample (the model's ``online_replay``, 0.5:
:func:`replay_count`): the past keeps a voice in proportion to the rows it had.

The sample is saved with the learner's state (its part with the SGD iterates), so a learner
restarted from it goes on as it would have. Replayed rows are SGD steps but not rows
learned: no count of learned points or rows includes them.
"""

from __future__ import annotations

import numpy as np

#: The rows a learner's sample holds at most (of 124 features: 4 MB). Ten passes over a KITTI
#: scan after Oakland lost Oakland's test cloud as much with 32,768 as with this.
REPLAY_ROWS = 8_192


class ReplaySample:
    """An even sample of at most ``capacity`` of the rows added to it (reservoir sampling,
    Vitter's algorithm R), each row a tuple of arrays of one length (features, labels, ...).

    >>> sample = ReplaySample(4, seed=0)
    >>> sample.add(np.arange(10.0)[:, None], np.arange(10))
    >>> sample.seen, len(sample)
    (10, 4)
    >>> X, y = sample.draw(3)
    >>> X.shape, bool(np.all(X[:, 0] == y))
    ((3, 1), True)
    """

    def __init__(self, capacity: int = REPLAY_ROWS, seed=0):
        if capacity < 0:
            raise ValueError(f"a replay sample holds 0 rows or more, not {capacity}")
        self.capacity, self.seed = int(capacity), seed
        self.seen = 0  # rows added, the sample's among them
        self.draws = 0  # batches drawn, for each draw's generator
        self._columns: list[np.ndarray] | None = None

    def __len__(self) -> int:
        return min(self.seen, self.capacity)

    def _rng(self, what: int, count: int) -> np.random.Generator:
        return np.random.default_rng([*np.atleast_1d(self.seed).tolist(), what, count])

    def add(self, *columns) -> None:
        """Rows, one per index of each of ``columns``, offered to the sample."""
        n = len(columns[0])
        if any(len(c) != n for c in columns):
            raise ValueError("the columns of a batch of rows must be of one length")
        if n == 0 or self.capacity == 0:
            self.seen += n
            return
        if self._columns is None:
            self._columns = [np.empty((self.capacity, *np.shape(c)[1:]), np.asarray(c).dtype) for c in columns]
        elif len(columns) != len(self._columns):
            raise ValueError(f"rows of {len(columns)} columns offered to a sample of {len(self._columns)}")
        # row t of the stream (0-based) takes a place while the sample is not full, then
        # replaces a uniform place of the first t + 1 when that place lies within the sample
        t = self.seen + np.arange(n)
        free = t < self.capacity
        place = np.where(free, t, 0)
        later = ~free
        if later.any():
            u = self._rng(0, self.seen).random(int(later.sum()))
            place[later] = (u * (t[later] + 1)).astype(np.int64)
        keep = free | (place < self.capacity)
        # where two rows of one batch draw one place, the later one is what the
        # sequential algorithm leaves there
        rows, places = np.flatnonzero(keep), place[keep]
        last = np.unique(places[::-1], return_index=True)[1]
        rows, places = rows[::-1][last], places[::-1][last]
        for store, c in zip(self._columns, columns, strict=True):
            store[places] = np.asarray(c)[rows]
        self.seen += n

    def draw(self, count: int) -> tuple[np.ndarray, ...]:
        """``count`` rows drawn from the sample (with replacement), each column an array."""
        held = len(self)
        if held == 0 or count <= 0:
            return tuple(np.empty((0, *c.shape[1:]), c.dtype) for c in self._columns or ())
        at = self._rng(1, self.draws).integers(0, held, int(count))
        self.draws += 1
        return tuple(c[at] for c in self._columns)

    def keep(self, mask_of) -> None:
        """Drop the held rows for which ``mask_of(*columns)`` (a boolean array over the held
        rows) is False: rows of a class that was removed. The sample goes on as a sample of
        the rows kept."""
        held = len(self)
        if held == 0:
            return
        kept = np.flatnonzero(mask_of(*(c[:held] for c in self._columns)))
        for c in self._columns:
            c[:len(kept)] = c[kept]
        self.seen = len(kept)

    def held(self) -> tuple[np.ndarray, ...]:
        """The columns of the rows held (views), in the order :meth:`add` took them."""
        return tuple(c[:len(self)] for c in self._columns or ())

    def restore(self, seen: int, draws: int, columns) -> None:
        """The sample as :attr:`seen`, :attr:`draws` and :meth:`held` gave it (a saved
        state); ValueError for columns that cannot be such a sample."""
        columns = [np.asarray(c) for c in columns]
        held = min(int(seen), self.capacity)
        if seen < 0 or draws < 0 or any(len(c) != held for c in columns):
            raise ValueError(f"a replay sample of {seen} rows seen holds {held} rows, not {[len(c) for c in columns]}")
        self.seen, self.draws, self._columns = int(seen), int(draws), None
        if held:
            self._columns = [np.empty((self.capacity, *c.shape[1:]), c.dtype) for c in columns]
            for store, c in zip(self._columns, columns, strict=True):
                store[:held] = c

    def clear(self) -> None:
        """An empty sample, for rows that no longer sample the world (a class was added)."""
        self.seen, self._columns = 0, None


def replay_count(new_rows: int, held: int, share: float) -> int:
    """Rows to replay beside ``new_rows`` new ones from a sample holding ``held``, at ``share``
    (0.5: half as many past rows as new ones, half again the work of the batch).

    >>> replay_count(1000, 50, 0.5), replay_count(1000, 0, 0.5), replay_count(0, 50, 0.5)
    (500, 0, 0)
    """
    return int(round(share * new_rows)) if held else 0
