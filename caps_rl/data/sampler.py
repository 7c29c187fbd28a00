"""CAPSPrioritizedSampler: draw replay samples by the rarity of their cluster, as a TorchRL sampler.

Why not a ``PrioritizedSampler`` subclass: a frequency priority changes every member of a cluster at
once, so every re-clustering would rewrite all N leaves of PER's segment trees (O(N log N)). Here the
priority lives per cluster (O(K)); per storage slot we keep only a cluster code and a cluster-sorted
index of the slots, so a draw is O(batch) and a re-clustering is one O(N) rebuild.

Data layout (N = ``max_capacity``, K = ``num_clusters``, B = 65536 slots per block):

- ``codes[slot] = cluster_id + 2``: 0 = the slot holds no data, 1 = unlabelled (``cluster_id == -1``),
  2..K+1 = clusters; uint8 for K <= 254 (1 byte per slot), else int16 (2 bytes).
- Group ``g = code - 1`` in [0, K]: group 0 pools the unlabelled samples, group 1 + c is cluster c.
- Main index, rebuilt lazily in O(N): ``perm[pos]`` = low 16 bits of the slot at position ``pos`` of
  the slots sorted by (group, slot) (2 bytes per slot); ``seg_end`` = cumulative end position of each
  (group, block) run, so ``slot = block * B + perm[pos]``.
- Pending overlay: slots whose code changed since the last rebuild (a bitset of N/8 bytes plus an
  int32 list of at most N/8 entries). A small write updates counts and the overlay in O(write);
  a draw then takes a cluster member either from the overlay list or, by rejection of overlay slots,
  from the main index. Past N/8 changed slots (or a cluster more than half stale) the next draw
  rebuilds the index instead.

Memory beyond the storage, per slot: codes 1 byte (2 for K > 254) + perm 2 + pending bitset 0.125
+ pending list <= 0.5 + run guide 0.016 (<= 0.125 where runs are short), i.e. at most 3.75 bytes
(4.75 for K > 254), plus
16 (K + 1) bytes per block of 65536 slots for the run tables, plus O(K). While it runs, a rebuild
holds per-block sort orders next to the new perm (2 more bytes per slot).

Draw: one uniform u per item from the buffer's generator (``rb.set_rng`` /
``ReplayBuffer(generator=...)``, so seeded runs repeat exactly): its group is where u falls in the
CDF of the group masses ``n_g * priority_g``, its rank inside the group is where u falls inside
that group's CDF step. Group and run lookups go through guide tables (branch-free gathers).

Draws are made up to ``prefetch`` batches at a time and handed out batch by batch. Why: inside
``rb.sample()`` the storage gather between two draws evicts the sampler's tables from the caches, so
a lone 256-item draw cost 2.5x what it costs in a tight loop (about 135 against 52 us at 1M items);
one draw of 16 batches touches them once. A refill draws twice as many batches as the last one if
that was used up, and one batch if it was not, so a write between every two draws (online collection)
costs no extra draws. The ahead-drawn batches are dropped as soon as anything
could change them: a write, a re-clustering, a new setting, another batch size or generator
(``rb.set_rng``, or ``manual_seed`` with another seed). The uniforms are the same ones that batch-by-
batch draws would take from the generator (torch draws them in sequence), so without a pending
overlay the batches are exactly those of ``prefetch=1``.
"""

from __future__ import annotations

import errno
import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import is_tensor_collection
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from caps_rl.sim.contract import UNLABELLED  # the sample contract's

__all__ = ["CAPSPrioritizedSampler", "UNLABELLED", "WEIGHTINGS", "MAX_CLUSTERS"]

WEIGHTINGS = ("inverse", "effective_number", "nested")
UNLABELLED_MODES = ("cluster", "max")
MAX_CLUSTERS = 32765  # int16 codes hold cluster_id + 2 <= 32766
_UINT8_MAX_CLUSTERS = 254  # uint8 codes hold cluster_id + 2 <= 255
_EMPTY_CODE = 0
_UNLABELLED_CODE = 1
_CODE_OFFSET = 2  # code = cluster_id + 2
_BLOCK_BITS = 16  # perm keeps the low 16 bits of a slot: 2 bytes per slot
_SLICE_RUNS = 4096  # up to this many (group, block) runs the rebuild copies them slice by slice
_PENDING_DIVISOR = 8  # rebuild once more than max_capacity / 8 slots changed since the last rebuild
_MAX_STALE_FRACTION = 0.5  # ... or once a cluster's indexed members are more than half stale
_REJECTION_ROUNDS = 8  # vectorised redraws of stale main-index hits before the exact slow path
_CANDIDATES = 3  # tries per draw and round
_GUIDE_STEPS = 4  # guide-table lookups fix up at most this many run boundaries, then bisect
_GROUP_GUIDE_BITS = 10  # the group CDF guide table has 2**10 entries (>= 4 per group) ...
_GROUP_GUIDE_MAX_BITS = 16  # ... grown until each bucket holds at most one CDF step
_GRID = 1 << 53  # uniforms are drawn as 53-bit integers: u = bits / 2**53
_SEG_GUIDE_SHIFT = 8  # one int32 run guide entry per 256 index positions (0.016 bytes per slot) ...
_SEG_GUIDE_MIN_SHIFT = 5  # ... down to one per 32 where runs are short
_STATE_VERSION = 1
_ARRAYS = ("codes", "perm", "seg_end", "main_counts", "pending", "pending_bits")
_EMPTY_STORAGE_ERROR = "Cannot sample from an empty storage."
_ONE = np.uint64(1)
_PREFETCH = 16  # batches drawn in one go (see the module docstring)


class _IdTypeError(TypeError, ValueError):
    """A non-integer index or cluster id: a TypeError that also reads as the contract's ValueError."""


def _check_number(name: str, value: Any, *, low: float, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not (low <= value <= high) or math.isnan(value):
        raise ValueError(f"{name} must be in [{low}, {high}], got {name}={value}")
    return value


def _check_int(name: str, value: Any, *, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if not low <= int(value) <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {name}={value}")
    return int(value)


def _as_int_tensor(value: Any, what: str) -> torch.Tensor:
    """``value`` as a CPU integer tensor; floats, bools and complex values are refused by name."""
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    tensor = torch.as_tensor(value)
    if tensor.dtype == torch.bool or tensor.is_floating_point() or tensor.is_complex():
        raise _IdTypeError(f"{what} must be integers, got dtype {tensor.dtype}")
    return tensor.detach().cpu()


def _ranges(slots: np.ndarray, capacity: int) -> list[tuple[int, int]] | None:
    """The 1-2 slices ``slots`` covers when it is a (wrapping) run ``a, a+1, ...``, else None."""
    n = slots.size
    if n == 0 or n > capacity:
        return None
    a = int(slots[0])
    if not 0 <= a < capacity:
        return None
    head = min(n, capacity - a)
    if int(slots[head - 1]) != a + head - 1 or not np.array_equal(
        slots[:head], np.arange(a, a + head)
    ):
        return None
    if head == n:
        return [(a, a + n)]
    tail = n - head
    if int(slots[head]) != 0 or not np.array_equal(slots[head:], np.arange(tail)):
        return None
    return [(a, capacity), (0, tail)]


def _dedup_last(slots: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drops repeated slots; the last value given for a slot wins (like sequential writes)."""
    if slots.size < 2:
        return slots, values
    order = np.argsort(slots, kind="stable")
    ordered = slots[order]
    keep = np.empty(slots.size, dtype=bool)
    keep[-1] = True
    np.not_equal(ordered[1:], ordered[:-1], out=keep[:-1])
    if keep.all():
        return slots, values
    pick = order[keep]
    return slots[pick], values[pick]


def _max_interior(bucket: np.ndarray, inside: np.ndarray) -> int:
    """Most edges strictly inside one guide bucket: the fix-up steps a lookup may need."""
    bucket = bucket[inside]
    return int(np.bincount(bucket).max()) if bucket.size else 0


def _fix_up(edges: np.ndarray, guess: np.ndarray, value: np.ndarray, steps: int) -> np.ndarray:
    """``searchsorted(edges, value, "right")`` from guide-table guesses at most ``steps`` short.

    Branch-free gathers beat a bisection on fresh random keys. ``steps == 1``: one unconditional
    fix-up; otherwise up to _GUIDE_STEPS checked fix-ups, then an exact bisection of the rest.
    """
    index = guess  # a fresh gather (int32 guide entries): fixed up in place
    if steps == 0:
        return index
    if steps == 1:
        index += edges[index] <= value
        return index
    for _ in range(_GUIDE_STEPS):
        step = edges[index] <= value
        if not step.any():
            return index
        index += step
    return np.searchsorted(edges, value, side="right")


class CAPSPrioritizedSampler(Sampler):
    r"""Context-Aware Priority Sampling: a replay sampler that draws by the rarity of a sample's cluster.

    A drop-in :class:`~torchrl.data.replay_buffers.Sampler` for any TorchRL ``ReplayBuffer`` or
    ``TensorDictReplayBuffer``. Each stored item carries a cluster id (``-1`` = unlabelled); the
    sampler reads it from the written data (entry ``cluster_key``) whenever the buffer writes, or
    takes it from :meth:`update_clusters` (a re-clustering of the whole buffer is one call).

    Priority of an item in cluster ``c`` holding ``n_c`` items:

    - ``weighting="inverse"``: :math:`p_c = n_c^{-\alpha}` (alpha 1: every cluster drawn equally
      often; alpha 0: uniform over items);
    - ``weighting="effective_number"``: :math:`p_c = \left(\frac{1 - b}{1 - b^{n_c}}\right)^{\alpha}`
      (the class-balanced "effective number" weight; alpha 1 gives the formula itself);
    - ``weighting="nested"``: two-level ids ``c = o * nested_inner + i`` (an outer cluster ``o`` and
      an inner one ``i`` within it, e.g. a residual VQ's two codes): an outer cluster is drawn with
      probability :math:`\propto n_o^{1 - \alpha}`, an inner one within it
      :math:`\propto n_{o,i}^{1 - \alpha}`, then an item uniformly; unlabelled items are one more
      outer cluster.

    Unlabelled items get ``unlabelled_priority``: ``"cluster"`` (default) pools them as one more
    cluster with the same formula (so an all-unlabelled buffer is sampled uniformly), ``"max"`` gives
    them the priority of the rarest live cluster (new data is seen early, as in PER), a float
    ``>= 0`` is an absolute per-item priority in the units above.

    A draw picks a cluster with probability :math:`n_c p_c / \sum_k n_k p_k`, then an item of it
    uniformly. With ``beta > 0`` the info dict carries importance weights under ``"priority_weight"``
    (the key TorchRL losses read), normalised by the maximum as in PER:
    :math:`w_i = (p_i / \min_j p_j)^{-\beta}`.

    Args:
        max_capacity (int): number of slots; at least the storage's ``max_size`` (its number of
            elements when the storage has ``ndim > 1``).
        num_clusters (int): K, cluster ids live in ``[-1, K)``. Defaults to 64.
        alpha (float): priority exponent, ``>= 0``. Defaults to 1.0 (fully balanced).
        beta (float): importance-weight exponent, ``>= 0``; 0 adds no weights. Defaults to 0.0.
        weighting (str): ``"inverse"``, ``"effective_number"`` or ``"nested"``. Defaults to
            ``"inverse"``.
        cluster_key (NestedKey): entry of the stored TensorDict holding the cluster id.
            Defaults to ``"cluster_id"``. Data without it is stored as unlabelled.
        unlabelled_priority (str or float): see above. Defaults to ``"cluster"``.

    Keyword Args:
        b (float): the effective-number base, in (0, 1). Defaults to 0.999.
        nested_inner (int): inner clusters per outer one (``weighting="nested"``); must divide
            ``num_clusters``. Defaults to 8.
        prefetch (int): batches drawn in one go and handed out one per ``sample`` call, dropped
            when the data, the clusters, a setting, the batch size or the generator change
            (``rb.set_rng``). 1 draws at every call. Defaults to 16. A generator re-seeded in
            place with the seed it had (``gen.manual_seed(s)`` twice) is not seen: give the buffer
            the generator again with ``rb.set_rng(gen)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from caps_rl import CAPSPrioritizedSampler
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(1000),
        ...     sampler=CAPSPrioritizedSampler(1000, num_clusters=4, beta=0.4),
        ...     batch_size=32,
        ... )
        >>> ids = torch.tensor([0] * 900 + [1] * 90 + [2] * 10, dtype=torch.int16)
        >>> _ = rb.extend(TensorDict({"obs": torch.randn(1000, 3), "cluster_id": ids}, [1000]))
        >>> batch = rb.sample()  # about a third of it from cluster 2
        >>> sorted(batch.keys())
        ['cluster_id', 'index', 'obs', 'priority_weight']
    """

    def __init__(
        self,
        max_capacity: int,
        num_clusters: int = 64,
        alpha: float = 1.0,
        beta: float = 0.0,
        weighting: str = "inverse",
        cluster_key: Any = "cluster_id",
        unlabelled_priority: float | str = "cluster",
        *,
        b: float = 0.999,
        prefetch: int = _PREFETCH,
        nested_inner: int = 8,
    ) -> None:
        self._capacity = _check_int("max_capacity", max_capacity, low=1, high=2**31 - 1)
        self._k = _check_int("num_clusters", num_clusters, low=1, high=MAX_CLUSTERS)
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got weighting={weighting!r}")
        self._weighting = weighting
        self._inner = _check_int("nested_inner", nested_inner, low=1, high=MAX_CLUSTERS)
        if weighting == "nested" and self._k % self._inner:
            raise ValueError(
                f"nested_inner={nested_inner} must divide num_clusters={num_clusters} "
                "(ids are outer * nested_inner + inner)"
            )
        self._b = _check_number("b", b, low=0.0, high=1.0)
        if not 0.0 < self._b < 1.0:
            raise ValueError(f"b must be in the open interval (0, 1), got b={b}")
        self._alpha = _check_number("alpha", alpha, low=0.0)
        self._beta = _check_number("beta", beta, low=0.0)
        self._unlabelled = self._check_unlabelled(unlabelled_priority)
        self._prefetch = _check_int("prefetch", prefetch, low=1, high=2**20)
        if not isinstance(cluster_key, (str, tuple)) or not cluster_key:
            raise ValueError(f"cluster_key must be a str or a tuple of str, got {cluster_key!r}")
        self.cluster_key = cluster_key
        self._code_dtype = np.uint8 if self._k <= _UINT8_MAX_CLUSTERS else np.int16
        self._groups = self._k + 1  # group 0 = unlabelled, 1 + c = cluster c
        self._nblk = -(-self._capacity // (1 << _BLOCK_BITS))
        self._segbase = (
            np.arange(self._groups * self._nblk, dtype=np.int64) % self._nblk
        ) << _BLOCK_BITS
        self._pending_cap = max(1, self._capacity // _PENDING_DIVISOR)
        self._ndim = 1
        self._shape: tuple[int, ...] | None = None
        self._known_storage: Storage | None = None
        self._warned_missing_key = False
        self._reset_state()

    # ------------------------------------------------------------------ configuration
    @staticmethod
    def _check_unlabelled(value: float | str) -> float | str:
        if isinstance(value, str):
            if value not in UNLABELLED_MODES:
                raise ValueError(
                    f"unlabelled_priority must be one of {UNLABELLED_MODES} or a float >= 0, "
                    f"got {value!r}"
                )
            return value
        return _check_number("unlabelled_priority", value, low=0.0)

    @property
    def alpha(self) -> float:
        return self._alpha

    @alpha.setter
    def alpha(self, value: float) -> None:
        self._alpha = _check_number("alpha", value, low=0.0)
        self._tables_dirty = True

    @property
    def beta(self) -> float:
        return self._beta

    @beta.setter
    def beta(self, value: float) -> None:
        self._beta = _check_number("beta", value, low=0.0)
        self._tables_dirty = True

    @property
    def num_clusters(self) -> int:
        return self._k

    @property
    def max_capacity(self) -> int:
        return self._capacity

    @property
    def weighting(self) -> str:
        return self._weighting

    @property
    def unlabelled_priority(self) -> float | str:
        return self._unlabelled

    @unlabelled_priority.setter
    def unlabelled_priority(self, value: float | str) -> None:
        self._unlabelled = self._check_unlabelled(value)
        self._tables_dirty = True

    @property
    def cluster_ids(self) -> torch.Tensor:
        """Current cluster id per slot (int16; -1 unlabelled, -2 slot holds no data). A copy."""
        return torch.from_numpy(self._codes.astype(np.int16) - _CODE_OFFSET)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(max_capacity={self._capacity}, num_clusters={self._k}, "
            f"alpha={self._alpha}, beta={self._beta}, weighting={self._weighting!r}, "
            f"unlabelled_priority={self._unlabelled!r}, items={self._num_items()})"
        )

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self._codes = np.zeros(self._capacity, dtype=self._code_dtype)
        self._counts = np.zeros(self._k + 2, dtype=np.int64)  # per code, current
        self._counts[_EMPTY_CODE] = self._capacity
        self._perm = np.zeros(0, dtype=np.uint16)
        self._seg_end = np.zeros(self._groups * self._nblk, dtype=np.int64)
        self._main_counts = np.zeros(self._groups, dtype=np.int64)  # per group, at the last rebuild
        self._main_start = np.zeros(self._groups, dtype=np.int64)
        self._pending_bits = np.zeros(-(-self._capacity // 64), dtype=np.uint64)
        self._n_pending = 0
        self._clear_pending()  # pending list (sorted by group once the tables are fresh), chunks
        self._seg_guide = None
        self._seg_shift, self._seg_steps = _SEG_GUIDE_SHIFT, 1
        self._needs_rebuild = False
        self._tables_dirty = True
        self._depth = 1  # batches the next refill draws: doubles while refills are used up
        self._drop_prefetched()

    def _drop_prefetched(self) -> None:
        """Forget the batches drawn ahead; if some went unused, the next refill draws one batch
        (a write between every two draws, as in online collection, then costs no extra draws)."""
        ahead = getattr(self, "_ahead", None)
        if ahead is not None and self._ahead_pos < ahead[0].size:
            self._depth = 1
        self._ahead: tuple | None = None  # (slots, groups, batch size, generator, its seed)
        self._ahead_pos = 0

    def _num_items(self) -> int:
        return int(self._capacity - self._counts[_EMPTY_CODE])

    def _empty(self) -> None:
        self._reset_state()
        self._known_storage = None

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_known_storage"] = None
        state["_tables_dirty"] = True
        state["_ahead"], state["_ahead_pos"] = None, 0
        return state

    # ------------------------------------------------------------------ storage contact
    def _attach(self, storage: Storage) -> None:
        """Checks the storage fits and learns its shape; reads its data once if we hold none."""
        if storage is self._known_storage and self._counts[_EMPTY_CODE] < self._capacity:
            return  # the hot path: a storage already checked, and items already indexed
        self._known_storage = None
        max_size = getattr(storage, "max_size", None)
        if max_size is not None and max_size > self._capacity:
            raise ValueError(
                f"max_capacity={self._capacity} is smaller than the storage's max_size={max_size}: "
                "build the sampler with max_capacity >= the storage's number of elements"
            )
        ndim = int(getattr(storage, "ndim", 1))
        if ndim > 1:
            shape = getattr(storage, "_total_shape", None)
            if shape is None:
                shape = getattr(storage, "shape", None)
            if shape is not None:
                shape = tuple(int(s) for s in shape)
                if math.prod(shape) > self._capacity:
                    raise ValueError(
                        f"max_capacity={self._capacity} is smaller than the storage's "
                        f"{math.prod(shape)} elements (shape {shape})"
                    )
                self._shape = shape
        self._ndim = ndim
        if ndim == 1 or self._shape is not None:
            self._known_storage = storage  # dropped by __getstate__, reset by _empty
        n = len(storage)
        if n > 0 and self._num_items() == 0:
            # a sampler meeting a storage that already holds data (a second buffer on a shared
            # storage, a sampler swapped in): index what is there, in flat order
            self._write_from_storage(storage, np.arange(n, dtype=np.int64))

    def _read_ids(self, storage: Storage, slots: np.ndarray) -> torch.Tensor | None:
        """Cluster ids of the given flat slots as stored under ``cluster_key``; None if absent."""
        content = getattr(storage, "_storage", None)
        index = torch.from_numpy(slots)
        if is_tensor_collection(content):
            column = content.get(self.cluster_key, None)
            if column is None:
                return None
            if self._ndim > 1:
                column = column.reshape(-1, *column.shape[self._ndim :])
            if column.ndim > 1:
                if column.shape[1:].numel() != 1:
                    raise ValueError(
                        f"entry {self.cluster_key!r} must hold one cluster id per item, "
                        f"got per-item shape {tuple(column.shape[1:])}"
                    )
                column = column.reshape(-1)
            return column[index.to(column.device)].cpu()
        try:  # other storages (e.g. ListStorage of TensorDicts): ask for the items
            data = storage.get(
                index if self._ndim == 1 else torch.unravel_index(index, self._shape)
            )
        except Exception:  # noqa: BLE001 - an unreadable storage leaves the items unlabelled
            return None
        if is_tensor_collection(data):
            value = data.get(self.cluster_key, None)
            return None if value is None else torch.as_tensor(value).reshape(-1).cpu()
        if isinstance(data, Sequence) and len(data) == slots.size:
            values = []
            for item in data:
                if is_tensor_collection(item) or isinstance(item, dict):
                    value = item.get(self.cluster_key, None)
                    if value is None:
                        return None
                    values.append(torch.as_tensor(value).reshape(-1))
                else:
                    return None
            return torch.cat(values).cpu() if values else None
        return None

    def _write_from_storage(self, storage: Storage, slots: np.ndarray) -> None:
        ids = self._read_ids(storage, slots)
        if ids is None:
            if not self._warned_missing_key:
                warnings.warn(
                    f"{type(self).__name__}: the written data has no {self.cluster_key!r} entry; "
                    "the items are unlabelled until update_clusters() labels them",
                    stacklevel=3,
                )
                self._warned_missing_key = True
            codes = np.full(slots.size, _UNLABELLED_CODE, dtype=self._code_dtype)
            self._assign(slots, codes, require_live=False)
            return
        try:
            codes = self._codes_of(ids, slots.size, what=f"stored entry {self.cluster_key!r}")
        except ValueError:
            # keep the sampler consistent with the storage (the data is written): unlabelled
            codes = np.full(slots.size, _UNLABELLED_CODE, dtype=self._code_dtype)
            self._assign(slots, codes, require_live=False)
            raise
        self._assign(slots, codes, require_live=False)

    # ------------------------------------------------------------------ index / id validation
    def _flat_slots(self, index: Any, storage: Storage | None, *, what: str) -> np.ndarray:
        """Flat slot numbers (int64) of ``index``: ints, 1-D tensors or [n, ndim] coordinates."""
        if storage is not None:
            self._attach(storage)
        if isinstance(index, tuple):
            index = torch.stack([torch.as_tensor(i) for i in index], -1)
        tensor = _as_int_tensor(index, what)
        if self._ndim > 1:
            if tensor.ndim == 0 or tensor.shape[-1] != self._ndim:
                raise ValueError(
                    f"{what} for a storage with ndim={self._ndim} must be coordinates of shape "
                    f"[n, {self._ndim}], got shape {tuple(tensor.shape)}"
                )
            if self._shape is None:
                raise ValueError(f"{what}: the storage shape is unknown until data is written")
            coords = tensor.reshape(-1, self._ndim).numpy().astype(np.int64, copy=False)
            bad = ((coords < 0) | (coords >= np.asarray(self._shape))).any(1)
            if bad.any():
                raise ValueError(
                    f"{what} {coords[bad][0].tolist()} is outside the storage shape {self._shape}"
                )
            return np.ravel_multi_index(tuple(coords.T), self._shape).astype(np.int64, copy=False)
        slots = tensor.reshape(-1).numpy().astype(np.int64, copy=False)
        if slots.size:
            lo, hi = int(slots.min()), int(slots.max())
            if lo < 0 or hi >= self._capacity:
                bad = lo if lo < 0 else hi
                raise ValueError(f"{what} {bad} is outside [0, max_capacity={self._capacity})")
        return slots

    def _codes_of(self, cluster_ids: Any, n: int, *, what: str) -> np.ndarray:
        """Validated codes (cluster_id + 2) for ``n`` items; a scalar id is broadcast."""
        ids = _as_int_tensor(cluster_ids, what)
        if ids.ndim > 0 and ids.numel() != n:
            raise ValueError(f"got {n} indices but {ids.numel()} {what} (shape {tuple(ids.shape)})")
        if ids.numel():
            lo, hi = (int(v) for v in torch.aminmax(ids.reshape(-1)))
            if lo < UNLABELLED or hi >= self._k:
                bad = lo if lo < UNLABELLED else hi
                raise ValueError(
                    f"{what} contains {bad}, outside [-1, num_clusters={self._k}) (-1 = unlabelled)"
                )
        ids = ids.reshape(-1).numpy()
        codes = np.empty(n, dtype=self._code_dtype)
        np.add(ids, _CODE_OFFSET, out=codes, casting="unsafe")  # broadcasts a scalar id
        return codes

    # ------------------------------------------------------------------ writes
    def _assign(self, slots: np.ndarray, new: np.ndarray, *, require_live: bool) -> None:
        """Sets the codes of ``slots``; keeps counts exact and the index patched or marked stale."""
        if slots.size == 0:
            return
        pieces = _ranges(slots, self._capacity)
        big = slots.size > self._pending_cap
        if pieces is None and not big:
            slots, new = _dedup_last(slots, new)
        if require_live:
            if pieces is not None:
                empty = any((self._codes[a:z] == _EMPTY_CODE).any() for a, z in pieces)
            else:
                empty = bool((self._codes[slots] == _EMPTY_CODE).any())
            if empty:
                held = self._codes[slots] == _EMPTY_CODE
                raise ValueError(
                    f"slot {int(slots[held][0])} holds no data: only written slots can be "
                    "(re)clustered (write through the buffer first)"
                )
        if big:  # a re-clustering or a large write: recount and rebuild lazily, O(N)
            if pieces is not None:
                start = 0
                for a, z in pieces:
                    self._codes[a:z] = new[start : start + z - a]
                    start += z - a
            else:
                self._codes[slots] = new
            self._recount()
            self._needs_rebuild = True
            self._clear_pending()
            self._tables_dirty = True
            return
        old = self._codes[slots]
        changed = old != new
        if not changed.any():
            return
        if not changed.all():
            slots, old, new = slots[changed], old[changed], new[changed]
        self._codes[slots] = new
        self._counts += np.bincount(new, minlength=self._k + 2)
        self._counts -= np.bincount(old, minlength=self._k + 2)
        self._tables_dirty = True
        if not self._needs_rebuild:
            self._add_pending(slots)

    def _recount(self) -> None:
        """Items per code, from scratch (O(N); torch's bincount is the fast one)."""
        counts = torch.bincount(torch.from_numpy(self._codes), minlength=self._k + 2)
        self._counts = counts.numpy().astype(np.int64)

    def _add_pending(self, slots: np.ndarray) -> None:
        word = slots >> 6
        bit = _ONE << (slots & 63).astype(np.uint64)
        fresh = (self._pending_bits[word] & bit) == 0
        if not fresh.all():
            self._pending_sorted = False  # a pending slot moved group: re-sort the whole list
        if not fresh.any():
            return
        np.bitwise_or.at(self._pending_bits, word[fresh], bit[fresh])
        self._pending_chunks.append(slots[fresh].astype(np.int32))
        self._n_pending += int(fresh.sum())
        if self._n_pending > self._pending_cap:
            self._needs_rebuild = True
            self._clear_pending()

    def _clear_pending(self) -> None:
        if self._n_pending:
            self._pending_bits.fill(0)
        self._pending = np.zeros(0, dtype=np.int32)
        self._pending_chunks = []
        self._pending_q = np.zeros(self._groups, dtype=np.int64)  # per group, of self._pending
        self._pending_sorted = True  # self._pending is sorted by group and _pending_q counts it
        self._n_pending = 0

    # ------------------------------------------------------------------ TorchRL notifications
    def mark_update(self, index: int | torch.Tensor, *, storage: Storage | None = None) -> None:
        """Called by the writer after ``storage.set``: reads the cluster ids of the written items.

        Every buffer attached to a storage is notified, so buffers sharing a storage stay in sync.
        Negative indices (TorchRL's "not written" marker) are skipped. Without a storage the new
        items are unlabelled.
        """
        if storage is not None and self._num_items() == 0 and len(storage) > 0:
            self._attach(storage)  # reads everything the storage holds, including this write
            return
        slots = self._written_slots(index, storage)
        if storage is None:
            self._assign(
                slots, np.full(slots.size, _UNLABELLED_CODE, self._code_dtype), require_live=False
            )
            return
        self._write_from_storage(storage, slots)

    def _written_slots(self, index: Any, storage: Storage | None) -> np.ndarray:
        if storage is not None:
            self._attach(storage)
        if isinstance(index, tuple):
            index = torch.stack([torch.as_tensor(i) for i in index], -1)
        tensor = _as_int_tensor(index, "written index")
        if tensor.numel() and bool((tensor < 0).any()):
            keep = (tensor >= 0).all(-1) if (self._ndim > 1 and tensor.ndim > 1) else tensor >= 0
            tensor = tensor[keep]
        return self._flat_slots(tensor, None, what="written index")

    def add(self, index: int | torch.Tensor) -> None:
        self._label_new_slots(index)

    def extend(self, index: torch.Tensor) -> None:
        self._label_new_slots(index)

    def _label_new_slots(self, index: Any) -> None:
        # mark_update (called first by TorchRL writers) normally did the work; a slot still empty
        # here was written without it, so it becomes an unlabelled item
        slots = self._written_slots(index, None)
        empty = self._codes[slots] == _EMPTY_CODE
        if empty.any():
            slots = slots[empty]
            self._assign(
                slots, np.full(slots.size, _UNLABELLED_CODE, self._code_dtype), require_live=False
            )

    # ------------------------------------------------------------------ public updates
    def update_clusters(
        self,
        index: int | Sequence[int] | torch.Tensor,
        cluster_ids: int | Sequence[int] | torch.Tensor,
        *,
        storage: Storage | None = None,
    ) -> None:
        """Sets the cluster of stored items; one call re-clusters the whole buffer in O(N).

        Args:
            index: flat slot numbers (int, sequence or 1-D tensor; ``[n, ndim]`` coordinates for
                a storage with ``ndim > 1``), e.g. ``torch.arange(len(rb))`` or ``sample["index"]``.
            cluster_ids: one integer id in ``[-1, num_clusters)`` per index, or a single id.
                If an index repeats, its last id wins.

        Keyword Args:
            storage: the buffer's storage (optional): lets the sampler index data it has not
                seen written.
        """
        slots = self._flat_slots(index, storage, what="index")
        codes = self._codes_of(cluster_ids, slots.size, what="cluster ids")
        self._assign(slots, codes, require_live=True)

    def update_priority(
        self,
        index: int | torch.Tensor,
        priority: int | torch.Tensor,
        *,
        storage: Storage | None = None,
    ) -> None:
        """TorchRL's priority entry point: ``priority`` holds cluster ids (see :meth:`update_clusters`).

        So ``rb.update_priority(index, ids)`` and a ``TensorDictReplayBuffer(priority_key=
        "cluster_id")`` work. Indices equal to -1 (TorchRL's "skip" marker) are dropped.
        """
        if storage is not None:
            self._attach(storage)
        if isinstance(index, tuple):
            index = torch.stack([torch.as_tensor(i) for i in index], -1)
        index = _as_int_tensor(index, "index")
        priority = _as_int_tensor(priority, "cluster ids (priority)")
        coords = self._ndim > 1 and index.ndim > 1
        valid = (index >= 0).all(-1) if coords else index >= 0
        if index.numel() and not bool(valid.all()):
            if priority.ndim > 0:
                if priority.numel() != valid.numel():
                    raise ValueError(
                        f"got {valid.numel()} indices but {priority.numel()} cluster ids"
                    )
                priority = priority.reshape(valid.shape)[valid]
            index = index[valid]
        self.update_clusters(index, priority, storage=storage)

    # ------------------------------------------------------------------ index rebuild and tables
    def _rebuild(self) -> None:
        """O(N) rebuild of the cluster-sorted index from the codes; clears the pending overlay.

        Each block of 2**16 slots is sorted on its own (a cache-sized radix sort whose local
        indices are the perm entries already), then the (group, block) runs are laid out
        group-major.
        """
        self._needs_rebuild = True  # until done: an interrupted rebuild is redone
        self._perm = np.zeros(0, dtype=np.uint16)  # released first: the peak stays +2 bytes/slot
        block, width = 1 << _BLOCK_BITS, self._k + 2
        local, counts = [], np.empty((self._nblk, width), dtype=np.int64)
        for b in range(self._nblk):
            codes = self._codes[b * block : (b + 1) * block]
            local.append(np.argsort(codes, kind="stable").astype(np.uint16))
            counts[b] = np.bincount(codes, minlength=width)
        run = counts[:, 1:].T  # [group, block]: live items of each run
        self._seg_end = np.cumsum(run.ravel())
        first = (np.cumsum(counts, axis=1) - counts)[:, 1:]  # [block, group]: run start in local
        size = int(self._seg_end[-1]) if self._seg_end.size else 0
        perm = np.empty(size, dtype=np.uint16)
        if self._groups * self._nblk <= _SLICE_RUNS:
            pos, run_l, first_l = 0, run.tolist(), first.T.tolist()
            for g in range(self._groups):
                for b, n in enumerate(run_l[g]):
                    if n:
                        start = first_l[g][b]
                        perm[pos : pos + n] = local[b][start : start + n]
                        pos += n
        elif size:  # many runs: one vectorised gather from the block-major concatenation
            base = np.concatenate(([0], np.cumsum([x.size for x in local])[:-1]))
            source = (base[:, None] + first).T.ravel()
            target = np.concatenate(([0], self._seg_end[:-1]))
            perm[:] = np.concatenate(local)[
                np.arange(size) + np.repeat(source - target, run.ravel())
            ]
        self._perm = perm
        self._build_seg_guide()
        self._main_counts = self._counts[1:].copy()
        self._main_start = np.concatenate(([0], np.cumsum(self._main_counts)[:-1]))
        self._clear_pending()
        self._needs_rebuild = False
        self._tables_dirty = True

    def _build_seg_guide(self) -> None:
        """Run guide table: the run holding index position ``k << shift``, for every k."""
        self._seg_guide = None
        if self._nblk == 1 or not self._perm.size:
            return
        inner = self._seg_end[self._seg_end < self._perm.size]  # run ends inside the index
        choice = None
        for shift in range(_SEG_GUIDE_SHIFT, _SEG_GUIDE_MIN_SHIFT - 1, -1):
            steps = _max_interior(inner >> shift, inner != (inner >> shift) << shift)
            if choice is None or steps < choice[1]:
                choice = (shift, steps)
            if steps <= 1:
                break
        shift, steps = choice
        starts = np.arange(0, self._perm.size, 1 << shift, dtype=np.int64)
        self._seg_guide = np.searchsorted(self._seg_end, starts, side="right").astype(np.int32)
        self._seg_shift, self._seg_steps = shift, steps

    def _group_priority(self, n: np.ndarray) -> np.ndarray:
        """Per-item priority of each group (0 where the group is empty)."""
        nf = n.astype(np.float64)
        live = nf > 0
        safe = np.maximum(nf, 1.0)
        if self._weighting == "inverse":
            prio = np.power(safe, -self._alpha)
        elif self._weighting == "nested":
            inner = nf[1:].reshape(-1, self._inner)  # [outer, inner] counts
            outer = np.concatenate([nf[:1], inner.sum(1)])  # unlabelled: one more outer cluster
            p_outer = np.where(outer > 0, np.power(np.maximum(outer, 1.0), 1.0 - self._alpha), 0.0)
            p_outer = p_outer / max(p_outer.sum(), 1e-300)
            w = np.where(inner > 0, np.power(np.maximum(inner, 1.0), 1.0 - self._alpha), 0.0)
            p_inner = w / np.maximum(w.sum(1, keepdims=True), 1e-300)
            prio = np.empty_like(nf)
            prio[0] = p_outer[0] / safe[0]
            prio[1:] = (p_outer[1:, None] * p_inner / np.maximum(inner, 1.0)).reshape(-1)
        else:
            prio = np.power((1.0 - self._b) / -np.expm1(safe * math.log(self._b)), self._alpha)
        prio = np.where(live, prio, 0.0)
        if isinstance(self._unlabelled, float):
            prio[0] = self._unlabelled if live[0] else 0.0
        elif self._unlabelled == "max":
            labelled = prio[1:][live[1:]]
            prio[0] = (labelled.max() if labelled.size else 1.0) if live[0] else 0.0
        return prio

    def _refresh(self) -> None:
        """Brings index and sampling tables up to date (lazily, only when something changed).
        Only `_draw_ahead` calls it, after dropping the batches drawn from the old tables."""
        if self._needs_rebuild:
            self._rebuild()
        n = self._counts[1:]
        if self._n_pending:
            self._sort_pending()
            q = self._pending_q
            fresh = n - q  # indexed members of each group not in the overlay
            stale = self._main_counts - fresh
            if ((fresh > 0) & (stale > _MAX_STALE_FRACTION * self._main_counts)).any():
                self._rebuild()
                self._refresh()
                return
            self._pending_start = np.concatenate(([0], np.cumsum(q)[:-1]))
            self._fresh = fresh
            self._main_float = self._main_counts.astype(np.float64)
        prio = self._group_priority(n)
        mass = n * prio
        cum = np.cumsum(mass)
        self._total_mass = float(cum[-1]) if cum.size else 0.0
        if self._total_mass > 0:
            # the CDF on the 2**53 grid of the uniform bits: every comparison is exact integer
            cdf = np.minimum(np.round(cum / self._total_mass * _GRID), _GRID).astype(np.int64)
            cdf[cum >= self._total_mass] = _GRID  # bits < 2**53 never land on trailing empties
            low = np.concatenate(([0], cdf[:-1]))
            width = cdf - low
            drawn = width > 0
            # rank of the bits inside their group: (bits - low) * n / width, in [0, n)
            self._cdf, self._cdf_low = cdf, low
            self._rank_scale = np.where(drawn, n / np.where(drawn, width, 1), 0.0)
            self._rank_last = np.maximum(n - 1, 0)
            inner = cdf[cdf < _GRID]
            choice = None
            for bits in range(_GROUP_GUIDE_BITS, _GROUP_GUIDE_MAX_BITS + 1, 2):
                shift = 53 - bits
                steps = _max_interior(inner >> shift, inner != (inner >> shift) << shift)
                if choice is None or steps < choice[1]:
                    choice = (shift, steps)
                if steps <= 1 and (1 << bits) >= 4 * self._groups:
                    break
            shift, steps = choice
            starts = np.arange(1 << (53 - shift), dtype=np.int64) << shift
            self._group_guide = np.searchsorted(cdf, starts, side="right").astype(np.int32)
            self._guide_shift, self._guide_steps = shift, steps
            self._first_pos = self._main_start
            self._last_pos = self._main_start + self._rank_last
        if self._beta > 0 and self._total_mass > 0:
            drawable = prio > 0
            with np.errstate(divide="ignore"):
                weight = np.power(prio / prio[drawable].min(), -self._beta)
            self._weight = np.where(drawable, weight, 0.0).astype(np.float32)
        self._tables_dirty = False

    def _sort_pending(self) -> None:
        """Pending slots sorted (stably) by group, merging new chunks into the sorted list."""
        if self._pending_sorted:
            if not self._pending_chunks:
                return
            new = np.concatenate(self._pending_chunks)
            codes = self._codes[new]
            new = new[np.argsort(codes, kind="stable")]  # radix sort: small integer keys
            q_new = np.bincount(codes, minlength=self._k + 2)[1:]
            group_end = np.cumsum(self._pending_q)
            self._pending = np.insert(self._pending, np.repeat(group_end, q_new), new)
            self._pending_q = self._pending_q + q_new
        else:
            pending = np.concatenate([self._pending, *self._pending_chunks])
            codes = self._codes[pending]
            self._pending = pending[np.argsort(codes, kind="stable")]
            self._pending_q = np.bincount(codes, minlength=self._k + 2)[1:].astype(np.int64)
            self._pending_sorted = True
        self._pending_chunks = []

    def _slots_at(self, pos: np.ndarray) -> np.ndarray:
        """Slots (int64) at positions of the main index."""
        low = self._perm[pos]
        if self._nblk == 1:
            return low.astype(np.int64)
        seg = _fix_up(self._seg_end, self._seg_guide[pos >> self._seg_shift], pos, self._seg_steps)
        return self._segbase[seg] + low

    def _uniform(self, n: int) -> np.ndarray:
        """n uniforms on the 2**-53 grid of [0, 1) from the buffer's generator (as torch.rand)."""
        bits = torch.randint(0, _GRID, (n,), dtype=torch.int64, generator=self._rng)
        return bits.numpy() * (1.0 / _GRID)

    def _in_pending(self, slots: np.ndarray) -> np.ndarray:
        bit = _ONE << (slots & 63).astype(np.uint64)
        return (self._pending_bits[slots >> 6] & bit) != 0

    # ------------------------------------------------------------------ sampling
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor | tuple, dict]:
        if storage is not None and storage is not self._known_storage:
            self._attach(storage)
            if len(storage) == 0:
                raise RuntimeError(_EMPTY_STORAGE_ERROR)
        batch_size = _check_int("batch_size", batch_size, low=0, high=2**31 - 1)
        ahead = self._ahead
        valid = not (
            ahead is None
            or self._tables_dirty
            or ahead[2] != batch_size
            or ahead[3] is not self._rng
            or (self._rng is not None and ahead[4] != self._rng.initial_seed())
        )
        if not valid or self._ahead_pos + batch_size > ahead[0].size:
            if valid:  # used up without a change in between: draw further ahead next time
                self._depth = min(2 * self._depth, self._prefetch)
            ahead = self._draw_ahead(batch_size)
        start, self._ahead_pos = self._ahead_pos, self._ahead_pos + batch_size
        index = torch.from_numpy(ahead[0][start : self._ahead_pos])
        info: dict[str, torch.Tensor] = {}
        if self._beta > 0:
            info["priority_weight"] = torch.from_numpy(
                self._weight[ahead[1][start : self._ahead_pos]]
            )
        if self._ndim > 1 and self._shape is not None:
            return torch.unravel_index(index, self._shape), info
        return index, info

    def _draw_ahead(self, batch_size: int) -> tuple:
        """Up to ``prefetch`` batches of draws from the current tables (refreshed first if stale)."""
        self._drop_prefetched()
        if self._num_items() == 0:
            raise RuntimeError(_EMPTY_STORAGE_ERROR + " (the sampler holds no written items)")
        if self._tables_dirty or self._needs_rebuild:
            self._refresh()
        if self._total_mass <= 0:
            raise RuntimeError(
                "all stored items have zero priority: every item is unlabelled and "
                f"unlabelled_priority={self._unlabelled!r}"
            )
        n = batch_size * self._depth
        # one uniform per draw: its group through the CDF, its rank from where it fell inside
        bits = torch.randint(0, _GRID, (n,), dtype=torch.int64, generator=self._rng)
        bits = bits.numpy()  # u = bits / 2**53, uniform on [0, 1) as torch.rand's float64
        guess = self._group_guide[bits >> self._guide_shift]  # the top bits of u
        group = _fix_up(self._cdf, guess, bits, self._guide_steps)
        rank = ((bits - self._cdf_low[group]) * self._rank_scale[group]).astype(np.int64)
        if self._n_pending == 0:
            pos = np.minimum(self._first_pos[group] + rank, self._last_pos[group])
            slots = self._slots_at(pos)
        else:
            slots = self._draw_with_pending(group, np.minimum(rank, self._rank_last[group]))
        seed = None if self._rng is None else self._rng.initial_seed()
        self._ahead, self._ahead_pos = (slots, group, batch_size, self._rng, seed), 0
        return self._ahead

    def _draw_with_pending(self, group: np.ndarray, rank: np.ndarray) -> np.ndarray:
        """Uniform members when the overlay is live: rank < fresh_g -> main index, else overlay."""
        fresh = self._fresh[group]
        from_main = rank < fresh
        slots = np.empty(group.size, dtype=np.int64)
        over = np.flatnonzero(~from_main)
        if over.size:
            slots[over] = self._pending[self._pending_start[group[over]] + rank[over] - fresh[over]]
        todo = np.flatnonzero(from_main)
        for _ in range(_REJECTION_ROUNDS):  # uniform over indexed members, overlay slots rejected
            if not todo.size:
                return slots
            # _CANDIDATES i.i.d. tries per draw, the first fresh one wins: still uniform over
            # the fresh members, and one round almost always settles every draw
            g = np.tile(group[todo], _CANDIDATES)
            # u * m < m on the 2**-53 grid for m < 2**53: no clamp needed
            pos = self._main_start[g] + (self._uniform(g.size) * self._main_float[g]).astype(
                np.int64
            )
            cand = self._slots_at(pos).reshape(_CANDIDATES, todo.size)
            ok = ~self._in_pending(cand.ravel()).reshape(_CANDIDATES, todo.size)
            pick = cand[-1]
            for c in range(_CANDIDATES - 2, -1, -1):
                pick = np.where(ok[c], cand[c], pick)
            done = ok.any(0)
            slots[todo[done]] = pick[done]
            todo = todo[~done]
        for g in np.unique(group[todo]):  # exact slow path: list the fresh members of the group
            members = self._slots_at(
                np.arange(self._main_start[g], self._main_start[g] + self._main_counts[g])
            )
            members = members[~self._in_pending(members)]
            mine = todo[group[todo] == g]
            u = self._uniform(mine.size)
            slots[mine] = members[(u * members.size).astype(np.int64)]
        self._needs_rebuild = True  # such a stale index is worth rebuilding before the next draw
        return slots

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict[str, Any]:
        r"""Per-cluster counts and sampling probabilities, the effective sample size, live clusters.

        Scalars are Python numbers and per-cluster entries are lists of length ``num_clusters``,
        so ``wandb.log({f"sampler/{k}": v for k, v in stats.items() if not isinstance(v, list)})``
        and ``wandb.Histogram(stats["cluster_probability"])`` work as they are. The effective sample
        size is :math:`1 / \sum_i P(i)^2` over stored items: the number of items a draw is spread
        over (all items under uniform sampling, fewer the more the priority concentrates).
        """
        n = self._counts[1:]
        prio = self._group_priority(n)
        mass = n * prio
        total = float(mass.sum())
        share = mass / total if total > 0 else np.zeros_like(mass)
        items = self._num_items()
        sq = float((n * prio * prio).sum())
        ess = total * total / sq if sq > 0 else 0.0
        return {
            "num_items": items,
            "num_unlabelled": int(n[0]),
            "num_live_clusters": int((n[1:] > 0).sum()),
            "effective_sample_size": ess,
            "ess_fraction": ess / items if items else 0.0,
            "unlabelled_probability": float(share[0]),
            "max_cluster_probability": float(share[1:].max()) if n.size > 1 else 0.0,
            "cluster_counts": n[1:].tolist(),
            "cluster_probability": share[1:].tolist(),
        }

    # ------------------------------------------------------------------ checkpoints
    def _config(self) -> dict[str, Any]:
        return {
            "version": _STATE_VERSION,
            "max_capacity": self._capacity,
            "num_clusters": self._k,
            "alpha": self._alpha,
            "beta": self._beta,
            "weighting": self._weighting,
            "b": self._b,
            "unlabelled_priority": self._unlabelled,
            "needs_rebuild": self._needs_rebuild,
            "ndim": self._ndim,
            "shape": list(self._shape) if self._shape is not None else None,
            # only when used: the states of the other weightings stay as they were
            **({"nested_inner": self._inner} if self._weighting == "nested" else {}),
        }

    def _arrays(self) -> dict[str, np.ndarray]:
        pending = (
            np.concatenate([self._pending, *self._pending_chunks])
            if self._n_pending
            else (np.zeros(0, dtype=np.int32))
        )
        return {
            "codes": self._codes,
            "perm": self._perm,
            "seg_end": self._seg_end,
            "main_counts": self._main_counts,
            "pending": pending,
            "pending_bits": self._pending_bits,
        }

    def _restore(self, config: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        for key, mine in (("max_capacity", self._capacity), ("num_clusters", self._k)):
            if int(config[key]) != mine:
                raise ValueError(f"checkpoint has {key}={config[key]} but this sampler has {mine}")
        missing = [name for name in _ARRAYS if name not in arrays]
        if missing:
            raise ValueError(f"checkpoint lacks the sampler arrays {missing}")
        codes = np.asarray(arrays["codes"])
        if codes.shape != (self._capacity,) or codes.dtype != self._code_dtype:
            raise ValueError(
                f"checkpoint codes have shape {codes.shape} / dtype {codes.dtype}, expected "
                f"({self._capacity},) / {np.dtype(self._code_dtype)}"
            )
        self._alpha = float(config["alpha"])
        self._beta = float(config["beta"])
        self._weighting = config["weighting"]
        self._inner = int(config.get("nested_inner", self._inner))
        self._b = float(config["b"])
        self._unlabelled = self._check_unlabelled(config["unlabelled_priority"])
        self._ndim = int(config.get("ndim", 1))
        self._shape = tuple(config["shape"]) if config.get("shape") is not None else None
        self._codes = codes.copy()
        self._recount()
        self._perm = np.asarray(arrays["perm"]).astype(np.uint16, copy=True)
        self._seg_end = np.asarray(arrays["seg_end"]).astype(np.int64, copy=True)
        self._main_counts = np.asarray(arrays["main_counts"]).astype(np.int64, copy=True)
        self._main_start = np.concatenate(([0], np.cumsum(self._main_counts)[:-1]))
        self._pending_bits = np.asarray(arrays["pending_bits"]).astype(np.uint64, copy=True)
        self._pending = np.asarray(arrays["pending"]).astype(np.int32, copy=True)
        self._pending_chunks = []
        self._pending_sorted = False  # recounted (and re-sorted stably: the same order) lazily
        self._n_pending = int(self._pending.size)
        self._needs_rebuild = bool(config["needs_rebuild"])
        self._build_seg_guide()
        self._tables_dirty = True

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = dict(self._config())
        for name, array in self._arrays().items():
            if array.dtype == np.uint16:
                array = array.view(np.int16)
            elif array.dtype == np.uint64:
                array = array.view(np.int64)
            state[name] = torch.from_numpy(array.copy())
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        arrays = {}
        for name in _ARRAYS:
            if name in state_dict:
                array = torch.as_tensor(state_dict[name]).cpu().numpy()
                if name == "perm":
                    array = array.view(np.uint16)
                elif name == "pending_bits":
                    array = array.view(np.uint64)
                arrays[name] = array
        self._restore(state_dict, arrays)

    def dumps(self, path: str | Path) -> None:
        """Writes the sampler into directory ``path`` (``rb.dumps`` passes ``<path>/sampler``)."""
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        for name, array in self._arrays().items():
            np.save(path / f"{name}.npy", array, allow_pickle=False)
        with open(path / "caps_sampler.json", "w") as file:
            json.dump(self._config(), file)

    def loads(self, path: str | Path) -> None:
        path = Path(path).absolute()
        meta = path / "caps_sampler.json"
        if not meta.exists():
            raise FileNotFoundError(f"{meta} not found: not a {type(self).__name__} checkpoint")
        with open(meta) as file:
            config = json.load(file)
        arrays = {}
        for name in _ARRAYS:
            file = path / f"{name}.npy"
            if not file.exists():
                raise FileNotFoundError(errno.ENOENT, f"sampler array {name!r} missing", str(file))
            try:
                arrays[name] = np.load(file, allow_pickle=False)
            except ValueError as exc:  # truncated or not an .npy file: name the file
                raise ValueError(f"{file}: {exc}") from exc
        self._restore(config, arrays)
