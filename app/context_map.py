"""The context map: the paper's weighted multi-attribute self-organising map.

A grid of ``rows x cols`` nodes, each holding a context vector (one value per attribute,
normalised to [0, 1]) and, for each behaviour, neighbourhood-weighted vote statistics. It is
plain numpy and knows nothing of hardware, behaviour trees or plugins, so it can be used from
a notebook.

The rules, exactly as the paper describes them (``affecta-context.tex``, "Updating the context
representation" and "Behaviors in a context"):

* **Distance** between an input ``x`` and a node ``m`` is ``sum_i w_i * (x_i - m_i)**2`` with
  ``w_i`` the attribute's importance weight. The best-matching node is the argmin; **ties go to
  the lowest (row, col) in row-major order** (the first node numpy's ``argmin`` meets).
* **Update**: the winner moves by ``learning_rate * (x - m)``; every other node by
  ``learning_rate * 0.5**steps * (x - m)``, where ``steps`` is the Euclidean grid distance to
  the winner *rounded to the nearest integer*. So a side neighbour (1.0) and a diagonal one
  (1.41) both get ``lr/2``, the node two steps away (2.0) and the knight's move (2.24) ``lr/4``.
  We round because the paper speaks of the rate halving "with each distance step" in "the
  euclidean distance around it": steps are whole, distances are Euclidean. (No exact half
  distance exists on a grid, since ``sqrt(k)`` is never ``n + 0.5``, so rounding is unambiguous.)
  ``radius=R`` leaves nodes more than ``R`` steps away alone; ``None`` updates the whole grid.
  That is our reading: the paper says only that "the nearest contexts in the euclidean
  distance around it are also updated" with the rate halving per step, and gives no radius;
  with halving, a node five steps away moves by 1/32 of the winner's step.
* **Votes** spread with the same neighbourhood: for every node ``n`` with
  ``h = 0.5**steps(n, node)`` (and the same radius cut) ``wins[n, winner] += h``,
  ``votes[n, winner] += h`` and ``votes[n, loser] += h``. A vote therefore adds to the voted
  node the paper's raw count (one positive vote, one vote taken part in each), and to every
  other node a share halved with each step; with no radius (the default, as the paper) a node's
  ratio mixes its own votes with the weighted votes of the whole map, nearest counting most.
* **Missing attributes**: an input may hold NaN where a sensor could not measure. That
  attribute is left out of the distance and of the update for that input (SOM Toolbox style
  masking); an input with every attribute missing is an error.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.learning import BestRule, empirical_best

Node = tuple[int, int]
FloatArray = NDArray[np.float64]

_INTEGERS = (int, np.integer)
_FORMAT = "affecta-context-map"
_FORMAT_VERSION = 1


class ContextMap:
    """A weighted self-organising map of contexts with per-node behaviour vote statistics.

    Parameters
    ----------
    rows, cols:
        Grid size (the paper uses 10 x 10).
    n_attributes:
        Dimensions of a context vector.
    n_behaviors:
        Behaviours whose votes each node keeps (the paper's four intensities 0..3).
    weights:
        Importance weight per attribute (non-negative, finite, not all zero); default all 1.
    learning_rate:
        How far the winning node moves toward an input, in (0, 1].
    seed:
        Seed for the initial vectors, uniform random in [0, 1).
    radius:
        Neighbourhood cut in grid steps (``None``: the whole grid).
    attributes:
        A name for each dimension (default ``a0, a1, ...``): what each number means, so a map
        built from other attributes is never silently mixed with this one.
    """

    def __init__(
        self,
        rows: int = 10,
        cols: int = 10,
        n_attributes: int = 1,
        n_behaviors: int = 4,
        weights: ArrayLike | None = None,
        learning_rate: float = 0.5,
        seed: int | None = None,
        radius: float | None = None,
        attributes: Sequence[str] | None = None,
    ) -> None:
        for name, value in (("rows", rows), ("cols", cols), ("n_attributes", n_attributes)):
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(n_behaviors, int | np.integer) or n_behaviors < 2:
            raise ValueError(f"n_behaviors must be an integer >= 2, got {n_behaviors!r}")
        if not (isinstance(learning_rate, int | float) and 0 < learning_rate <= 1):
            raise ValueError(f"learning_rate must be in (0, 1], got {learning_rate!r}")
        if radius is not None and not (np.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius must be a finite number >= 0 or None, got {radius!r}")
        self.rows = int(rows)
        self.cols = int(cols)
        self.n_attributes = int(n_attributes)
        self.n_behaviors = int(n_behaviors)
        self.learning_rate = float(learning_rate)
        self.radius = None if radius is None else float(radius)
        self._weights = self._check_weights(weights)
        self._input_shape = (self.n_attributes,)
        self.attributes = self._check_attribute_names(attributes)
        rng = np.random.default_rng(seed)
        self._vectors: FloatArray = rng.random((self.rows, self.cols, self.n_attributes))
        # Vote statistics are kept behaviour-major, so one behaviour's grid is contiguous and a
        # vote is three plain in-place additions; `wins`/`votes` show them as (rows, cols, b).
        self._wins: FloatArray = np.zeros((self.n_behaviors, self.rows, self.cols))
        self._votes: FloatArray = np.zeros((self.n_behaviors, self.rows, self.cols))
        self._offsets = self._neighbourhood_by_offset()
        self._rate_offsets = self._offsets * self.learning_rate
        self._rate_offsets3 = self._rate_offsets[:, :, None]  # broadcasts over attributes
        # Scratch buffers reused by locate/update so the hot path allocates nothing large.
        self._diff: FloatArray = np.empty_like(self._vectors)
        self._sq: FloatArray = np.empty_like(self._vectors)
        self._dist: FloatArray = np.empty((self.rows, self.cols))
        self._flat_diff = self._diff.reshape(-1, self.n_attributes)
        self._flat_sq = self._sq.reshape(-1, self.n_attributes)
        self._flat_dist = self._dist.reshape(-1)
        self._flat_vectors = self._vectors.reshape(-1, self.n_attributes)
        self._version = 0  # bumped whenever the vectors change
        self._memo: tuple[int, bytes, Node] | None = None

    # ---------------------------------------------------------------- validation helpers

    def _check_weights(self, weights: ArrayLike | None) -> FloatArray:
        if weights is None:
            return np.ones(self.n_attributes)
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (self.n_attributes,):
            raise ValueError(
                f"weights must have one value per attribute ({self.n_attributes}), "
                f"got shape {w.shape}"
            )
        if not np.all(np.isfinite(w)):
            raise ValueError(f"weights must be finite, got {w.tolist()}")
        if np.any(w < 0):
            raise ValueError(f"weights must not be negative, got {w.tolist()}")
        if not np.any(w > 0):
            raise ValueError("weights must not all be zero: nothing would tell contexts apart")
        return w

    def _check_attribute_names(self, attributes: Sequence[str] | None) -> tuple[str, ...]:
        if attributes is None:
            return tuple(f"a{i}" for i in range(self.n_attributes))
        names = tuple(str(a) for a in attributes)
        if len(names) != self.n_attributes:
            raise ValueError(
                f"attributes must name each of the {self.n_attributes} dimensions, got {names}"
            )
        if len(set(names)) != len(names):
            raise ValueError(f"attribute names must be unique, got {names}")
        return names

    def _check_input(self, x: ArrayLike) -> tuple[FloatArray, NDArray[np.bool_] | None]:
        v = np.asarray(x, dtype=np.float64)
        if v.shape != self._input_shape:
            raise ValueError(
                f"an input needs {self.n_attributes} attribute values, got shape {v.shape}"
            )
        if math.isfinite(v.dot(v)):
            return v, None  # the common case (no NaN, no inf), decided by one reduction
        if np.any(np.isinf(v)):
            raise ValueError(f"an input must not hold inf, got {v.tolist()}")
        missing = np.isnan(v)
        if missing.all():
            raise ValueError("every attribute of this input is missing (NaN): nothing to place")
        if not missing.any():
            return v, None
        present = ~missing
        if not np.any(self.weights[present] > 0):
            raise ValueError(
                "every attribute this input holds has weight 0: it cannot be placed on the map"
            )
        return v, present

    def check_node(self, node: Sequence[int]) -> Node:
        """``node`` as a ``(row, col)`` of this grid, or a ValueError saying what is wrong."""
        if type(node) is tuple and len(node) == 2:
            r, c = node
            if type(r) is int and type(c) is int and 0 <= r < self.rows and 0 <= c < self.cols:
                return r, c  # the common case: a node this map returned
        try:
            r, c = (int(node[0]), int(node[1]))
            if len(node) != 2:
                raise TypeError
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"a node is a (row, col) pair, got {node!r}") from None
        if not (0 <= r < self.rows and 0 <= c < self.cols):
            raise ValueError(f"node {(r, c)} is outside the {self.rows}x{self.cols} grid")
        return r, c

    def _check_behavior(self, b: int, what: str) -> int:
        if type(b) is not int and (isinstance(b, bool) or not isinstance(b, _INTEGERS)):
            raise ValueError(f"{what} must be a behaviour index, got {b!r}")
        if not 0 <= b < self.n_behaviors:
            raise ValueError(f"{what} {b} is out of range 0..{self.n_behaviors - 1}")
        return int(b)

    # ---------------------------------------------------------------- neighbourhood

    def _neighbourhood_by_offset(self) -> FloatArray:
        """h = 0.5**round(distance) for every (row, col) offset, with the radius cut.

        Indexed by ``(dr + rows - 1, dc + cols - 1)``; the block for a winner is a view.
        """
        dr = np.arange(-(self.rows - 1), self.rows)[:, None]
        dc = np.arange(-(self.cols - 1), self.cols)[None, :]
        steps = np.rint(np.sqrt(dr * dr + dc * dc))
        h = 0.5**steps
        if self.radius is not None:
            h[steps > self.radius] = 0.0
        return h

    def neighbourhood(self, node: Sequence[int]) -> FloatArray:
        """The factor (``0.5**steps``, 0 beyond the radius) every node gets for ``node``."""
        r, c = self.check_node(node)
        return self._block(r, c).copy()

    def _block(self, r: int, c: int, table: FloatArray | None = None) -> FloatArray:
        """The neighbourhood factors (or ``table``'s) of every node for the winner (r, c)."""
        r0 = self.rows - 1 - r
        c0 = self.cols - 1 - c
        t = self._offsets if table is None else table
        return t[r0 : r0 + self.rows, c0 : c0 + self.cols]

    def _window(self, r: int, c: int) -> tuple[slice, slice]:
        """The rows/cols any update from (r, c) can touch (all, or the radius' square)."""
        if self.radius is None:
            return slice(None), slice(None)
        # steps <= R  <=>  distance < R + 0.5, so |dr| and |dc| are at most floor(R + 0.5).
        reach = int(np.floor(self.radius + 0.5))
        return (
            slice(max(0, r - reach), min(self.rows, r + reach + 1)),
            slice(max(0, c - reach), min(self.cols, c + reach + 1)),
        )

    # ---------------------------------------------------------------- the map's state

    @property
    def vectors(self) -> FloatArray:
        """The context vectors, shape ``(rows, cols, n_attributes)``, read-only.

        Assign a whole array to replace them; only the map's own rules change them in place.
        """
        view = self._vectors.view()
        view.flags.writeable = False
        return view

    @vectors.setter
    def vectors(self, value: ArrayLike) -> None:
        v = np.array(value, dtype=np.float64)
        if v.shape != self._vectors.shape:
            raise ValueError(f"vectors must have shape {self._vectors.shape}, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("vectors must be finite")
        self._vectors = v
        self._flat_vectors = v.reshape(-1, self.n_attributes)
        self._version += 1
        self._memo = None

    @property
    def wins(self) -> FloatArray:
        """Neighbourhood-weighted positive votes, shape ``(rows, cols, n_behaviors)``."""
        return np.moveaxis(self._wins, 0, -1)

    @wins.setter
    def wins(self, value: ArrayLike) -> None:
        self._wins = self._check_stats(value, "wins")

    @property
    def votes(self) -> FloatArray:
        """Neighbourhood-weighted votes taken part in, shape ``(rows, cols, n_behaviors)``."""
        return np.moveaxis(self._votes, 0, -1)

    @votes.setter
    def votes(self, value: ArrayLike) -> None:
        self._votes = self._check_stats(value, "votes")

    def _check_stats(self, value: ArrayLike, name: str) -> FloatArray:
        arr = np.array(value, dtype=np.float64)
        shape = (self.rows, self.cols, self.n_behaviors)
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{name} must be finite and non-negative")
        return np.ascontiguousarray(np.moveaxis(arr, -1, 0))

    @property
    def weights(self) -> FloatArray:
        """Importance weight of each attribute in the distance."""
        return self._weights

    @weights.setter
    def weights(self, value: ArrayLike) -> None:
        self._weights = self._check_weights(value)
        self._version += 1
        self._memo = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    # ---------------------------------------------------------------- the rules

    def distances(self, x: ArrayLike) -> FloatArray:
        """Weighted squared distance from ``x`` to every node, shape ``(rows, cols)`` (a new
        array: the caller may keep it)."""
        v, present = self._check_input(x)
        # the scratch buffers now hold x's differences, not those of the input last located,
        # so an update() of that input must compute its own again
        self._memo = None
        return np.array(self._distances(v, present))

    def _distances(self, v: FloatArray, present: NDArray[np.bool_] | None) -> FloatArray:
        if present is None:
            # on (nodes, attributes) views of the same buffers: 2-D ufuncs and dot are cheaper
            diff = np.subtract(v, self._flat_vectors, out=self._flat_diff)
            np.multiply(diff, diff, out=self._flat_sq)
            self._flat_sq.dot(self._weights, out=self._flat_dist)
            return self._dist
        diff_p = v[present] - self._vectors[:, :, present]
        return (diff_p * diff_p) @ self._weights[present]

    def _winner(self, v: FloatArray, present: NDArray[np.bool_] | None) -> Node:
        """The best-matching node; leaves ``v - vectors`` in ``self._diff`` for a full input.

        The last full input located is remembered (with the map's version), so an
        ``update(x)`` right after ``locate(x)``, the way the robot identifies a context and
        then learns it, reuses that distance computation instead of repeating it.
        """
        memo = self._memo
        if (
            present is None
            and memo is not None
            and memo[0] == self._version
            and memo[1] == v.tobytes()
        ):
            return memo[2]
        flat = int(self._distances(v, present).argmin())
        node = (flat // self.cols, flat % self.cols)
        self._memo = (self._version, v.tobytes(), node) if present is None else None
        return node

    def locate(self, x: ArrayLike) -> Node:
        """The best-matching node for ``x`` (ties: lowest row-major index). Changes nothing."""
        v, present = self._check_input(x)
        return self._winner(v, present)

    def update(self, x: ArrayLike) -> Node:
        """Move the best-matching node and its neighbours toward ``x``; return that node."""
        v, present = self._check_input(x)
        r, c = self._winner(v, present)
        if present is None and self.radius is None:
            # The whole grid moves: no slicing, everything in place in the scratch buffer.
            diff = self._diff
            np.multiply(diff, self._block(r, c, self._rate_offsets3), out=diff)
            np.add(self._vectors, diff, out=self._vectors)
        elif present is None:
            rs, cs = self._window(r, c)
            diff = self._diff[rs, cs]
            diff *= self._block(r, c, self._rate_offsets)[rs, cs, None]
            self._vectors[rs, cs] += diff
        else:
            rs, cs = self._window(r, c)
            h = self._block(r, c, self._rate_offsets)[rs, cs]
            idx = np.flatnonzero(present)
            block = self._vectors[rs, cs]  # a view: writing into it moves the map
            block[:, :, idx] += h[:, :, None] * (v[idx] - block[:, :, idx])
        self._version += 1
        self._memo = None
        return r, c

    def record_vote(self, node: Sequence[int], winner: int, loser: int) -> None:
        """A person preferred behaviour ``winner`` over ``loser`` in the context ``node``."""
        r, c = self.check_node(node)
        w = self._check_behavior(winner, "winner")
        lo = self._check_behavior(loser, "loser")
        if w == lo:
            raise ValueError(f"winner and loser must be different behaviours, both are {w}")
        if self.radius is None:
            h = self._block(r, c)
            for grid in (self._wins[w], self._votes[w], self._votes[lo]):
                np.add(grid, h, out=grid)
        else:
            rs, cs = self._window(r, c)
            h = self._block(r, c)[rs, cs]
            self._wins[w, rs, cs] += h
            self._votes[w, rs, cs] += h
            self._votes[lo, rs, cs] += h

    def fitness(self, node: Sequence[int]) -> FloatArray:
        """Positive votes / votes taken part in, per behaviour (NaN where it took part in none)."""
        r, c = self.check_node(node)
        votes = self._votes[:, r, c]
        wins = self._wins[:, r, c]
        return np.where(votes > 0, wins / np.where(votes > 0, votes, 1.0), np.nan)

    def best_behavior(self, node: Sequence[int], rule: BestRule | None = None) -> int | None:
        """The node's best behaviour by ``rule``, or None when no vote reached the node.

        ``rule`` is the learning strategy's :meth:`~app.learning.Strategy.best`, so that what
        a figure or report names is what the robot performs there; the default is the paper's
        :func:`~app.learning.empirical_best`: the highest fitness, ties to the behaviour with
        more votes, then to the lowest index.
        """
        r, c = self.check_node(node)
        name_best = empirical_best if rule is None else rule
        return name_best(self._wins[:, r, c], self._votes[:, r, c])

    def best_behavior_map(self, rule: BestRule | None = None) -> NDArray[np.int64]:
        """Best behaviour of every node by ``rule`` (as :meth:`best_behavior`), -1 where no
        vote has reached it (Figure 4's data)."""
        out = np.full((self.rows, self.cols), -1, dtype=np.int64)
        for r in range(self.rows):
            for c in range(self.cols):
                best = self.best_behavior((r, c), rule)
                if best is not None:
                    out[r, c] = best
        return out

    # ---------------------------------------------------------------- quality figures

    def _as_data(self, data: ArrayLike) -> FloatArray:
        arr = np.asarray(data, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != self.n_attributes:
            raise ValueError(
                f"data must be (n_samples, {self.n_attributes}), got shape {arr.shape}"
            )
        if arr.shape[0] == 0:
            raise ValueError("data holds no samples")
        return arr

    def quantization_error(self, data: ArrayLike) -> float:
        """Mean weighted distance ``sqrt(sum_i w_i (x_i - m_i)^2)`` from each sample to its node."""
        arr = self._as_data(data)
        return float(np.mean([np.sqrt(self.distances(x).min()) for x in arr]))

    def topographic_error(self, data: ArrayLike) -> float:
        """Share of samples whose best and second-best nodes are not grid neighbours.

        Neighbours are the 8 surrounding nodes (Chebyshev distance 1, diagonals included), as in
        MiniSom's rectangular topology.
        """
        arr = self._as_data(data)
        if self.rows * self.cols < 2:
            raise ValueError("a topographic error needs at least two nodes")
        errors = 0
        for x in arr:
            d = self.distances(x).ravel()
            first, second = np.argsort(d, kind="stable")[:2]
            r1, c1 = divmod(int(first), self.cols)
            r2, c2 = divmod(int(second), self.cols)
            errors += max(abs(r1 - r2), abs(c1 - c2)) > 1
        return errors / len(arr)

    def hit_counts(self, data: ArrayLike) -> NDArray[np.int64]:
        """How many samples each node is the best match for, shape ``(rows, cols)``."""
        arr = self._as_data(data)
        hits = np.zeros((self.rows, self.cols), dtype=np.int64)
        for x in arr:
            hits[self.locate(x)] += 1
        return hits

    def u_matrix(self) -> FloatArray:
        """Mean weighted distance from each node to its 4 side neighbours (the U-matrix)."""
        m = self._vectors
        total = np.zeros((self.rows, self.cols))
        count = np.zeros((self.rows, self.cols))

        def dist(a: FloatArray, b: FloatArray) -> FloatArray:
            return np.sqrt(((a - b) ** 2) @ self.weights)

        vertical = dist(m[1:], m[:-1])
        horizontal = dist(m[:, 1:], m[:, :-1])
        total[1:] += vertical
        total[:-1] += vertical
        count[1:] += 1
        count[:-1] += 1
        total[:, 1:] += horizontal
        total[:, :-1] += horizontal
        count[:, 1:] += 1
        count[:, :-1] += 1
        return np.divide(total, count, out=np.zeros_like(total), where=count > 0)

    # ---------------------------------------------------------------- persistence

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild this map exactly, as plain arrays (no pickle)."""
        return {
            "format": np.array(_FORMAT),
            "format_version": np.array(_FORMAT_VERSION),
            "shape": np.array([self.rows, self.cols, self.n_attributes, self.n_behaviors]),
            "learning_rate": np.array(self.learning_rate),
            "radius": np.array(np.nan if self.radius is None else self.radius),
            "weights": self.weights.copy(),
            "attributes": np.array(self.attributes, dtype=np.str_),
            "vectors": self._vectors.copy(),
            "wins": np.ascontiguousarray(self.wins),
            "votes": np.ascontiguousarray(self.votes),
        }

    @classmethod
    def from_arrays(cls, arrays: Any, source: str = "the arrays") -> ContextMap:
        """Rebuild a map from :meth:`to_arrays` output (or a loaded ``.npz``)."""
        try:
            if str(arrays["format"]) != _FORMAT:
                raise ValueError(f"{source} is not a saved context map")
            version = int(arrays["format_version"])
            if version > _FORMAT_VERSION:
                raise ValueError(
                    f"{source} was saved by a newer affecta (map format {version}); upgrade affecta"
                )
            rows, cols, n_attr, n_beh = (int(v) for v in arrays["shape"])
            radius = float(arrays["radius"])
            cm = cls(
                rows=rows,
                cols=cols,
                n_attributes=n_attr,
                n_behaviors=n_beh,
                weights=arrays["weights"],
                learning_rate=float(arrays["learning_rate"]),
                radius=None if np.isnan(radius) else radius,
                attributes=[str(a) for a in arrays["attributes"]],
            )
            vectors = np.asarray(arrays["vectors"], dtype=np.float64)
            wins = np.asarray(arrays["wins"], dtype=np.float64)
            votes = np.asarray(arrays["votes"], dtype=np.float64)
        except KeyError as exc:
            raise ValueError(f"{source} is not a saved context map (no {exc.args[0]!r})") from None
        cm.vectors = vectors
        cm.wins = wins
        cm.votes = votes
        if np.any(cm._wins > cm._votes + 1e-9):
            raise ValueError(f"{source}: vote statistics are inconsistent (wins beyond votes)")
        return cm

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the map to ``path`` as a ``.npz`` file (no pickle), atomically."""
        target = os.fspath(path)
        tmp = target + ".tmp"
        with open(tmp, "wb") as fh:
            np.savez(fh, **self.to_arrays())  # type: ignore[arg-type]
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        *,
        rows: int | None = None,
        cols: int | None = None,
        n_attributes: int | None = None,
        n_behaviors: int | None = None,
    ) -> ContextMap:
        """Read a map saved by :meth:`save`; optionally insist on its shape."""
        source = os.fspath(path)
        try:
            with np.load(source, allow_pickle=False) as data:
                cm = cls.from_arrays(data, source)
        except FileNotFoundError:
            raise ValueError(f"{source}: no such file") from None
        except (OSError, zipfile.BadZipFile, EOFError) as exc:
            raise ValueError(f"{source} is not a saved context map ({exc})") from None
        except ValueError as exc:
            if str(exc).startswith(source):
                raise
            raise ValueError(f"{source} is not a saved context map ({exc})") from None
        expected = {
            "rows": rows,
            "cols": cols,
            "n_attributes": n_attributes,
            "n_behaviors": n_behaviors,
        }
        for name, want in expected.items():
            got = getattr(cm, name)
            if want is not None and got != want:
                raise ValueError(f"{source} holds a map with {name}={got}, expected {want}")
        return cm

    def copy(self) -> ContextMap:
        """An independent deep copy."""
        return ContextMap.from_arrays(self.to_arrays())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ContextMap):
            return NotImplemented
        a, b = self.to_arrays(), other.to_arrays()
        return a.keys() == b.keys() and all(
            np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in a
        )

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        radius = "None" if self.radius is None else f"{self.radius:g}"
        return (
            f"ContextMap(rows={self.rows}, cols={self.cols}, attributes={list(self.attributes)}, "
            f"n_behaviors={self.n_behaviors}, learning_rate={self.learning_rate:g}, "
            f"radius={radius})"
        )
