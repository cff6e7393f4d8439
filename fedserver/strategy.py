"""Aggregation strategies: pure functions from client updates to a global model.

An update is ``(arrays, weight)``: a client's model weights and its experience weight
(environment steps trained on since the last round, say). The updates come either as a
sequence of such pairs or as ``StackedUpdates``, one float64 matrix whose row i is update
i laid out flat (what the server fills as uploads arrive, so that aggregating is one pass
over one matrix). Every function validates its input the same way: at least one update,
every update compatible with the first (same names, shapes, floating dtype, finite
values), every weight finite and non-negative. The aggregate is computed in float64 and
returned in the updates' dtype; a sequence and its ``stack`` give the same bits.

Speed (bench/fedserver_load.py, docs/results.md): FedAvg is one float64 matrix-vector
product (BLAS) over the stacked rows; the median and the trimmed mean sort blocks of
coordinates, each block transposed so that a coordinate's n values are contiguous (one
SIMD sort per row) and small enough to stay in cache. Finiteness is checked on what each
pass computes anyway (FedAvg's result, each sorted block's ends), not in a pass of its own.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import NoReturn, TypeAlias

import numpy as np

from fedserver.errors import IncompatibleUpdate
from fedserver.weights import Layout, NamedArrays, check_compatible, check_finite

Update: TypeAlias = tuple[NamedArrays, float]
"""One client's model weights and its experience weight."""

STRATEGIES = ("fedavg", "median", "trimmed_mean", "krum", "multi_krum", "clipped_mean")
"""Names ``aggregate`` knows (the mission schema's ``federation.strategy``)."""

__all__ = [
    "STRATEGIES",
    "StackedUpdates",
    "Update",
    "UpdateStack",
    "Updates",
    "aggregate",
    "clipped_mean",
    "fedavg",
    "krum",
    "median",
    "multi_krum",
    "stack",
    "trimmed_mean",
]

# Coordinates per sorted block: about 2 MiB of float32 whatever the client count, so a
# block, its sorted copy and its transposed middle stay in the core's cache.
_BLOCK_VALUES = 1 << 19

TILE = 16384
"""Coordinates per tile of ``StackedUpdates``: FedAvg is one BLAS call per tile, on the same
(n, TILE) shape whether the updates came stacked or as a list, hence the same bits; a list
needs only one tile's buffer at a time."""


@dataclass(frozen=True, eq=False)
class StackedUpdates:
    """n updates as float64 tiles: the updates' tensors flattened and laid end to end in
    ``layout`` order make a vector of ``layout.size`` coordinates per update; tile t holds
    coordinates [t * TILE, (t + 1) * TILE) of every update, zero past the end (float64
    holds float32 and float16 weights exactly)."""

    layout: Layout
    tiles: np.ndarray
    """float64 (n_tiles, n, TILE), C-contiguous."""
    weights: np.ndarray
    """float64 (n,): the experience weights."""

    def __len__(self) -> int:
        return int(self.weights.size)

    def tensor(self, name: str) -> np.ndarray:
        """float64 (n, elements): every update's tensor ``name`` (a copy)."""
        t = self.layout.names.index(name)
        lo, hi = self.layout.offsets[t], self.layout.offsets[t + 1]
        return np.concatenate(
            [self.tiles[k, :, a:b] for k, a, b, _, _ in _tile_spans(lo, hi)], axis=1
        )


Updates: TypeAlias = "Sequence[Update] | StackedUpdates"
"""What every strategy takes: a sequence of ``(arrays, weight)`` or its ``stack``."""


class UpdateStack:
    """Rows for up to ``capacity`` updates of one layout, filled slot by slot as they arrive.

    ``stacked()`` gives the filled slots in slot order: the server gives each selected client
    its slot by registration order, so a round aggregates to the same bits however its
    uploads were interleaved. The arrays are copied in; the caller's are not kept.
    """

    def __init__(self, layout: Layout, capacity: int) -> None:
        self.layout = layout
        self.capacity = capacity
        self._tiles = np.zeros((_n_tiles(layout), capacity, TILE), dtype=np.float64)
        self._weights = np.zeros(capacity, dtype=np.float64)
        self._filled = np.zeros(capacity, dtype=bool)

    def clear(self) -> None:
        """Empty every slot (the tiles' memory is kept for the next round)."""
        self._filled[:] = False
        self._weights[:] = 0.0

    def put(self, slot: int, arrays: NamedArrays, weight: float) -> None:
        """Copy one update into ``slot`` (its names, shapes and dtypes already checked)."""
        offsets = self.layout.offsets
        for t, name in enumerate(self.layout.names):
            flat = arrays[name].reshape(-1)
            for k, a, b, f0, f1 in _tile_spans(offsets[t], offsets[t + 1]):
                np.copyto(self._tiles[k, slot, a:b], flat[f0:f1])
        self._weights[slot] = weight
        self._filled[slot] = True

    def __len__(self) -> int:
        return int(self._filled.sum())

    def stacked(self) -> StackedUpdates:
        """The filled slots, in slot order (a view when every slot is filled)."""
        if self._filled.all():
            return StackedUpdates(self.layout, self._tiles, self._weights.copy())
        if not self._filled.any():
            raise ValueError("cannot aggregate an empty list of updates")
        keep = np.flatnonzero(self._filled)
        tiles = np.ascontiguousarray(self._tiles[:, keep, :])
        return StackedUpdates(self.layout, tiles, self._weights[keep])


def stack(updates: Sequence[Update]) -> StackedUpdates:
    """The updates as float64 tiles (checked as the module docstring says, finiteness
    aside: the strategies check that on their results)."""
    reference = _validate(updates)
    layout = Layout.of(reference)
    rows = UpdateStack(layout, len(updates))
    for slot, (arrays, weight) in enumerate(updates):
        rows.put(slot, arrays, weight)
    return rows.stacked()


def fedavg(updates: Updates) -> NamedArrays:
    """Weighted mean of the updates, each weighted by its experience weight.

    This is FedAvg as McMahan et al. define it: W_G = Σ n_i W_i / Σ n_i. The paper's Eq. 1
    writes a plain sum, W_G = Σ W_i, which would multiply the weights by the number of
    clients every round; we take the weighted mean instead. Equal weights give the plain
    (unweighted) mean.

    The weights are first scaled by a power of two that brings the largest into [0.5, 1)
    (exact, so the shares are the same bits as n_i / Σ n_i wherever that sum is finite):
    weights near the float maximum, which overflowed Σ n_i to inf and every share to 0, now
    give the right mean. The mean is one float64 matrix-vector product (BLAS) per tile of
    the stacked updates; a list is laid into one tile buffer at a time, so both give the
    same bits.
    """
    layout, weights, tile = _tiled(updates)
    shares = _shares(weights)
    flat = np.concatenate([np.dot(shares, tile(k)) for k in range(_n_tiles(layout))])
    # A NaN or inf in any update with a positive share makes its coordinate of the mean
    # NaN or inf: one check of the result covers them all. A zero share may be skipped by
    # BLAS, so those updates are checked on their own (rarely any).
    zero = np.flatnonzero(shares == 0.0).tolist()
    if not np.isfinite(flat[: layout.size]).all() or any(
        not all(np.isfinite(a).all() for a in _arrays_of(updates, i).values()) for i in zero
    ):
        _raise_non_finite(updates)
    return _split(flat, layout)


def median(updates: Updates) -> NamedArrays:
    """Coordinate-wise median of the updates; the experience weights are ignored.

    With an even number of updates a coordinate is the mean of its two middle values.
    Robust to fewer than half of the clients sending arbitrary (finite) values.
    """
    n = len(updates)

    def pick(ordered: np.ndarray) -> np.ndarray:
        if n % 2:
            return ordered[:, n // 2]
        low = ordered[:, n // 2 - 1].astype(np.float64)
        return (low + ordered[:, n // 2]) / 2

    return _coordinate_wise(updates, pick)


def trimmed_mean(updates: Updates, trim_ratio: float) -> NamedArrays:
    """Coordinate-wise mean after dropping the floor(trim_ratio * n) lowest and highest values.

    The experience weights are ignored. ``trim_ratio`` is in [0, 0.5); 0 is the plain mean.
    """
    if not 0.0 <= trim_ratio < 0.5:
        raise ValueError(f"trim_ratio must be in [0, 0.5), got {trim_ratio}")
    n = len(updates)
    # The tolerance keeps 0.3 * 10 = 3.0000000000000004 and 0.29 * 100 = 28.999999999999996
    # at 3 and 29; the cap keeps at least one value whatever the rounding.
    cut = min(math.floor(trim_ratio * n + 1e-9), (n - 1) // 2)

    def mean_of_middle(ordered: np.ndarray) -> np.ndarray:
        # Each coordinate's kept values summed one after another in ascending order: numpy
        # does so over axis 0 of a C-ordered (kept, coords) array of two or more coords;
        # of one coord it would sum pairwise, so that one is summed here.
        middle = np.ascontiguousarray(ordered[:, cut : n - cut].T, dtype=np.float64)
        if middle.shape[1] == 1:
            total = np.array([functools.reduce(operator.add, middle[:, 0].tolist())])
        else:
            total = np.add.reduce(middle, axis=0)
        return np.true_divide(total, n - 2 * cut)

    return _coordinate_wise(updates, mean_of_middle)


def krum(updates: Updates, byzantine: int) -> NamedArrays:
    """The update closest to its neighbours (Krum, Blanchard et al., NeurIPS 2017).

    Each update's score is the sum of its squared L2 distances to its n - f - 2 nearest
    other updates (f = ``byzantine``, the updates assumed adversarial; at least one
    neighbour); the update with the lowest score is returned as it is (the first on a
    tie). Robust to f Byzantine updates when n >= 2f + 3; the experience weights are
    ignored.
    """
    st, order = _krum_order(updates, byzantine)
    return _row(st, order[0])


def multi_krum(updates: Updates, byzantine: int) -> NamedArrays:
    """FedAvg over the n - f updates with the lowest Krum scores (Multi-Krum; f =
    ``byzantine``): Krum's robustness, with more of the honest updates averaged."""
    st, order = _krum_order(updates, byzantine)
    keep = np.sort(order[: max(1, len(st) - byzantine)])
    return fedavg(_subset(st, keep))


def clipped_mean(updates: Updates, base: NamedArrays | None = None) -> NamedArrays:
    """Centred clipping: ``base`` plus the mean of the updates' deltas from it, each delta
    longer than the round's median delta norm shortened to it (Karimireddy, He and Jaggi,
    ICML 2021, with the median norm as the radius). ``base`` None: the updates are deltas
    already (a zero base). The experience weights are ignored.

    An update at the norm bound, or a copy of an old model far from the base, then moves
    the mean no further than an honest update of median length does; a minority of
    attackers cannot shift the radius past the honest norms.
    """
    layout, weights, tile = _tiled(updates)
    n, tiles = weights.size, _n_tiles(layout)
    centre = np.zeros(tiles * TILE, dtype=np.float64)
    if base is not None:
        if sorted(base) != sorted(layout.names) or any(
            np.shape(base[name]) != shape
            for name, shape in zip(layout.names, layout.shapes, strict=True)
        ):
            raise IncompatibleUpdate("the base model's tensors differ from the updates'")
        centre[: layout.size] = np.concatenate(
            [np.asarray(base[name], dtype=np.float64).reshape(-1) for name in layout.names]
        )
    squares = np.zeros(n, dtype=np.float64)
    for k in range(tiles):
        delta = tile(k) - centre[k * TILE : (k + 1) * TILE]
        squares += np.einsum("ij,ij->i", delta, delta)
    norms = np.sqrt(squares)
    radius = float(np.median(norms))
    scale = np.divide(radius, norms, out=np.ones(n), where=norms > radius)
    # base + sum_i (scale_i / n) (u_i - base) = (1 - sum_i share_i) base + sum_i share_i u_i
    shares = scale / n
    keep = 1.0 - float(shares.sum())
    flat = np.concatenate(
        [np.dot(shares, tile(k)) + keep * centre[k * TILE : (k + 1) * TILE] for k in range(tiles)]
    )
    if not np.isfinite(flat[: layout.size]).all():
        _raise_non_finite(updates)
    return _split(flat, layout)


def aggregate(
    name: str,
    updates: Updates,
    *,
    trim_ratio: float = 0.1,
    byzantine: int = 1,
    base: NamedArrays | None = None,
) -> NamedArrays:
    """Aggregate with the strategy called ``name`` (one of ``STRATEGIES``).

    ``trim_ratio`` is read by ``trimmed_mean`` only, ``byzantine`` (f) by ``krum`` and
    ``multi_krum`` only, ``base`` (the model the updates started from; None for deltas) by
    ``clipped_mean`` only.
    """
    strategies: dict[str, Callable[[Updates], NamedArrays]] = {
        "fedavg": fedavg,
        "median": median,
        "trimmed_mean": lambda u: trimmed_mean(u, trim_ratio),
        "krum": lambda u: krum(u, byzantine),
        "multi_krum": lambda u: multi_krum(u, byzantine),
        "clipped_mean": lambda u: clipped_mean(u, base),
    }
    if name not in strategies:
        raise ValueError(f"unknown strategy {name!r}; expected one of {list(STRATEGIES)}")
    return strategies[name](updates)


# -- the pieces ---------------------------------------------------------------------------


def _validate(updates: Sequence[Update]) -> NamedArrays:
    """Check names, shapes, dtypes and weights; return the first update's arrays."""
    if len(updates) == 0:
        raise ValueError("cannot aggregate an empty list of updates")
    reference = updates[0][0]
    for i, (arrays, weight) in enumerate(updates):
        _check_weight(i, weight)
        try:
            check_compatible(reference, arrays, finite=False)
        except ValueError as err:
            raise type(err)(f"update {i} does not match update 0: {err}") from err
    return reference


def _check_weight(i: int, weight: float) -> None:
    if not math.isfinite(weight) or weight < 0:
        raise ValueError(f"update {i}: weight must be finite and non-negative, got {weight}")


def _check_weights(weights: np.ndarray) -> None:
    if weights.size == 0:
        raise ValueError("cannot aggregate an empty list of updates")
    for i, w in enumerate(weights.tolist()):
        _check_weight(i, w)


def _shares(weights: np.ndarray) -> np.ndarray:
    """weights / Σ weights, computed so that no weight or sum can overflow."""
    largest = float(weights.max())
    if largest <= 0.0:
        raise ValueError(
            f"fedavg needs a positive total weight; the {weights.size} updates weigh 0 in all"
        )
    _, exponent = math.frexp(largest)
    scaled = np.ldexp(weights, -exponent)  # exact: a power of two; the largest in [0.5, 1)
    total = float(scaled.sum())  # at most n: finite
    return scaled / total


def _tiled(updates: Updates) -> tuple[Layout, np.ndarray, Callable[[int], np.ndarray]]:
    """(layout, weights, tile): ``tile(k)`` is float64 (n, TILE), coordinates
    [k * TILE, (k + 1) * TILE) of every update, zero past the end. For a list, one buffer
    is filled again for each tile (use a tile before asking for the next)."""
    if isinstance(updates, StackedUpdates):
        _check_weights(updates.weights)
        stacked = updates
        return stacked.layout, stacked.weights, lambda k: stacked.tiles[k]
    layout = Layout.of(_validate(updates))
    weights = np.array([w for _, w in updates], dtype=np.float64)
    buffer = np.zeros((len(updates), TILE), dtype=np.float64)
    flats = [[arrays[name].reshape(-1) for name in layout.names] for arrays, _ in updates]
    bounds = list(zip(layout.offsets[:-1], layout.offsets[1:], strict=True))

    def tile(k: int) -> np.ndarray:
        lo, hi = k * TILE, min((k + 1) * TILE, layout.size)
        if hi - lo < TILE:
            buffer[:, hi - lo :] = 0.0
        for t, (t0, t1) in enumerate(bounds):
            if t1 <= lo or t0 >= hi:
                continue
            a, b = max(t0, lo), min(t1, hi)
            for row, tensors in zip(buffer, flats, strict=True):
                np.copyto(row[a - lo : b - lo], tensors[t][a - t0 : b - t0])
        return buffer

    return layout, weights, tile


def _krum_order(updates: Updates, byzantine: int) -> tuple[StackedUpdates, np.ndarray]:
    """The updates stacked, and their indices by increasing Krum score (ties by index)."""
    if byzantine < 0:
        raise ValueError(f"byzantine must be >= 0, got {byzantine}")
    st = updates if isinstance(updates, StackedUpdates) else stack(updates)
    _check_weights(st.weights)
    n = len(st)
    # Squared distances from a Gram matrix of the updates less the first (FL updates are
    # close to each other: centring keeps the cancellation small).
    gram = np.zeros((n, n))
    for k in range(st.tiles.shape[0]):
        centred = st.tiles[k] - st.tiles[k][0]
        gram += centred @ centred.T
    sq = np.diag(gram)
    dist = np.maximum(sq[:, None] + sq[None, :] - 2.0 * gram, 0.0)
    if not np.isfinite(dist).all():
        _raise_non_finite(st)
    neighbours = max(1, min(n - 1, n - byzantine - 2))
    scores = np.array(
        [np.sort(np.delete(dist[i], i))[:neighbours].sum() if n > 1 else 0.0 for i in range(n)]
    )
    return st, np.argsort(scores, kind="stable")


def _row(st: StackedUpdates, i: int) -> NamedArrays:
    flat = np.concatenate([st.tiles[k, i] for k in range(st.tiles.shape[0])])
    return _split(flat, st.layout)


def _subset(st: StackedUpdates, keep: np.ndarray) -> StackedUpdates:
    return StackedUpdates(st.layout, np.ascontiguousarray(st.tiles[:, keep, :]), st.weights[keep])


def _n_tiles(layout: Layout) -> int:
    return max(1, -(-layout.size // TILE))


def _tile_spans(lo: int, hi: int) -> Iterator[tuple[int, int, int, int, int]]:
    """(tile, first column, end column, first, end in [lo, hi)) of each tile the flat
    coordinates [lo, hi) fall in."""
    pos = lo
    while pos < hi:
        k = pos // TILE
        end = min(hi, (k + 1) * TILE)
        yield k, pos - k * TILE, end - k * TILE, pos - lo, end - lo
        pos = end


def _split(flat: np.ndarray, layout: Layout) -> NamedArrays:
    offsets = layout.offsets
    return {
        name: flat[offsets[t] : offsets[t + 1]].astype(dtype).reshape(shape)
        for t, (name, shape, dtype) in enumerate(
            zip(layout.names, layout.shapes, layout.dtypes, strict=True)
        )
    }


def _arrays_of(updates: Updates, i: int) -> NamedArrays:
    if isinstance(updates, StackedUpdates):
        return {name: updates.tensor(name)[i] for name in updates.layout.names}
    return updates[i][0]


def _raise_non_finite(updates: Updates) -> NoReturn:
    """Name the first update and tensor with a NaN or inf (a refusal's slow path)."""
    for i in range(len(updates)):
        for name, values in _arrays_of(updates, i).items():
            try:
                check_finite(name, values)
            except IncompatibleUpdate as err:
                raise IncompatibleUpdate(f"update {i} does not match update 0: {err}") from None
    raise ValueError("the weighted mean overflows the float64 range")


def _coordinate_wise(updates: Updates, reduce: Callable[[np.ndarray], np.ndarray]) -> NamedArrays:
    """Sort every coordinate's values and ``reduce`` each sorted block to one value each.

    A block is (coords, n), one coordinate's n values contiguous, sorted in the updates'
    dtype (float64 only if a tensor is float64: the order and the kept values are the same).
    """
    if len(updates) == 0:
        raise ValueError("cannot aggregate an empty list of updates")
    if isinstance(updates, StackedUpdates):
        _check_weights(updates.weights)
        layout, n = updates.layout, len(updates)
        wide = any(d.itemsize > 4 for d in layout.dtypes)
        sort_dtype = np.dtype(np.float64 if wide else np.float32)
        flat = np.empty(_n_tiles(layout) * TILE, dtype=np.float64)
        step = max(256, _BLOCK_VALUES // n)
        for k in range(_n_tiles(layout)):
            width = min(TILE, layout.size - k * TILE)
            for lo in range(0, width, step):
                hi = min(lo + step, width)
                block = updates.tiles[k, :, lo:hi].T.astype(sort_dtype, order="C")
                block.sort(axis=1)
                if not _ends_finite(block):
                    _raise_non_finite(updates)
                flat[k * TILE + lo : k * TILE + hi] = reduce(block)
        return _split(flat, layout)
    layout = Layout.of(_validate(updates))
    n = len(updates)
    step = max(256, _BLOCK_VALUES // n)
    out: NamedArrays = {}
    for name, shape, dtype in zip(layout.names, layout.shapes, layout.dtypes, strict=True):
        flats = [arrays[name].reshape(-1) for arrays, _ in updates]
        result = np.empty(math.prod(shape), dtype=dtype)
        for lo in range(0, result.size, step):
            hi = min(lo + step, result.size)
            block = np.stack([f[lo:hi] for f in flats], axis=1)
            block.sort(axis=1)
            if not _ends_finite(block):
                _raise_non_finite(updates)
            result[lo:hi] = reduce(block)
        out[name] = result.reshape(shape)
    return out


def _ends_finite(block: np.ndarray) -> bool:
    """NaN sorts last and -inf first: a sorted block's two ends show any non-finite value."""
    return bool(np.isfinite(block[:, 0]).all() and np.isfinite(block[:, -1]).all())
