"""The exact Flash ranking rule, written once (JAX, with numpy twins for the host paths).

For a query ``Q`` and a reference ``R`` (packed binary frames):

* overlap ``S = popcount(Q AND R)``;
* with Reference Activity Compensation (RAC) the score is ``S_w = |Q| * S /
  M`` with ``M = max(|R|, |Q|, 1)`` (the RAC weight ``|Q| / |R|`` when ``|R|
  > |Q|``, else 1), so for one query the ranking is that of ``S / M``;
  without RAC it is that of ``S`` (``M = 1``).

A *candidate* is a triple ``(s, m, i)``: overlap, RAC denominator, reference
index. ``a`` ranks before ``b`` when ``s_a / m_a > s_b / m_b``, or the two are
equal and ``i_a < i_b`` (ties go to the lowest reference index). The
comparison is exact: integer cross-multiplication ``s_a m_b > s_b m_a``,
split into two limbs when ``n_pixels**2`` would overflow int32 (``wide``).
``s = -1`` marks "no candidate" (padding); it loses to every real one.

Exact winner behind a float filter (:func:`exact_best`, :func:`best_by_index`):
a float32 key ``fl(s / m)`` is computed for every candidate; IEEE division is
correctly rounded, hence monotone, so every exact maximiser has ``key =
k_max``. The candidates ``key >= k_max - |k_max| * CANDIDATE_SLACK`` (safe
for any division error below ~2**-22) are then ranked exactly: start from
the lowest-index candidate and, while some candidate is strictly better,
move to the lowest-index strictly better one (usually zero iterations).

Host twins: two different fractions ``s / m`` with ``m < 2**26`` differ by
more than float64's resolution and equal ones round to the same double, so
float64 ``s / m`` ranks exactly on the host (:func:`host_rank`,
:func:`host_merge_best`).

Scores returned to users are ``S_w`` rounded to float32 (``S`` without RAC),
computed as ``fl(fl(|Q| * S) / M)`` in float32 by :func:`scores` and
:func:`host_scores` alike, so every layout returns bit-identical scores.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .checks import next_pow2

INVALID_INDEX = int(np.iinfo(np.int32).max)  #: index of "no candidate" (past every reference)
SMALL_PRODUCTS = 46340  #: n_pixels up to this: ``s1 * m2`` fits int32 (no 2-limb split)
CANDIDATE_SLACK = 2.0**-20  #: relative width of the float32 candidate filter


def needs_wide(n_pixels: int) -> bool:
    """Whether frames of ``n_pixels`` pixels need the 2-limb comparison (``wide=True``)."""
    return int(n_pixels) > SMALL_PRODUCTS


# --------------------------------------------------------------------------- comparisons


def compare(s1, m1, s2, m2, *, wide: bool):
    """``(s1/m1 > s2/m2, s1/m1 == s2/m2)`` exactly, for -1 <= s < 2**17, 1 <= m < 2**17.

    int32 arrays (broadcasting); ``wide`` splits ``m`` into two 8-bit limbs so
    that every product fits int32.
    """
    if not wide:
        a, b = s1 * m2, s2 * m1
        return a > b, a == b
    # s1*m2 - s2*m1 = (s1*h2 - s2*h1) * 256 + (s1*l2 - s2*l1), each part fits int32.
    h1, l1 = m1 >> 8, m1 & 255
    h2, l2 = m2 >> 8, m2 & 255
    high = s1 * h2 - s2 * h1
    low = s1 * l2 - s2 * l1
    carry = high + (low >> 8)  # arithmetic shift: floor division by 256
    rest = low & 255
    return (carry > 0) | ((carry == 0) & (rest > 0)), (carry == 0) & (rest == 0)


def better(a, b, *, wide: bool):
    """True where candidate ``a = (s, m, i)`` ranks before ``b`` (score, then lower index)."""
    gt, eq = compare(a[0], a[1], b[0], b[1], wide=wide)
    return gt | (eq & (a[2] < b[2]))


def keep_better(best, new, *, wide: bool = False, before=None):
    """Elementwise the better of two candidate triples (the top-1 block merge).

    ``before(a, b)``: the comparison (True where ``a`` ranks before ``b``);
    None = :func:`better` with ``wide``. The merges below take the same
    argument, so another ranking (the count baselines' lower-is-better,
    :mod:`flash_jax.search.count`) reuses them.
    """
    before = _comparison(before, wide)
    keep = before(best, new)
    return tuple(jnp.where(keep, x, y) for x, y in zip(best, new, strict=True))


def _comparison(before, wide: bool):
    if before is not None:
        return before
    return lambda a, b: better(a, b, wide=wide)


def initial_best(n_q: int, k: int = 1):
    """The running best before any reference: ``(-1, 1, INVALID_INDEX)``, ``(n_q,)`` or
    ``(n_q, k)`` int32 each."""
    shape = (n_q,) if k == 1 else (n_q, k)
    return (
        jnp.full(shape, -1, jnp.int32),
        jnp.ones(shape, jnp.int32),
        jnp.full(shape, INVALID_INDEX, jnp.int32),
    )


def scores(s, m, q_pop, *, rac: bool):
    """float32 ``S_w = |Q| * S / M`` (``S`` without RAC) of triples ``(n_q,)`` or ``(n_q, k)``."""
    score = s.astype(jnp.float32)
    if not rac:
        return score
    q = q_pop.astype(jnp.float32).reshape((-1,) + (1,) * (score.ndim - 1))
    return q * score / m.astype(jnp.float32)


# --------------------------------------------------------------------------- exact winners


def exact_best(s, m, *, axis: int, rac: bool, wide: bool):
    """Exact best ``(s, m, local index)`` along ``axis`` (keepdims), ties -> lowest index.

    ``s`` int32 with -1 for padding, ``m >= 1`` the denominators (ignored
    without RAC, where the max / lowest-index pass is exact by itself); the
    float filter of the module docstring otherwise.
    """
    n = s.shape[axis]
    iota = lax.broadcasted_iota(jnp.int32, s.shape, axis)
    if not rac:
        s_max = jnp.max(s, axis=axis, keepdims=True)
        i0 = jnp.min(jnp.where(s == s_max, iota, n), axis=axis, keepdims=True)
        return s_max, jnp.ones_like(s_max), i0
    key = s.astype(jnp.float32) / m.astype(jnp.float32)
    k_max = jnp.max(key, axis=axis, keepdims=True)
    cand = key >= k_max - jnp.abs(k_max) * jnp.float32(CANDIDATE_SLACK)

    def pick(mask):
        i = jnp.min(jnp.where(mask, iota, n), axis=axis, keepdims=True)
        i = jnp.minimum(i, n - 1)
        return (
            i,
            jnp.take_along_axis(s, i, axis=axis, mode="clip"),
            jnp.take_along_axis(m, i, axis=axis, mode="clip"),
        )

    def strictly_better(s_c, m_c):
        gt, _ = compare(s, m, s_c, m_c, wide=wide)
        return cand & gt

    i0, s0, m0 = pick(cand)

    def body(state):
        i, s_c, m_c, mask = state
        has = jnp.any(mask, axis=axis, keepdims=True)
        i_new, s_new, m_new = pick(mask)
        i = jnp.where(has, i_new, i)
        s_c = jnp.where(has, s_new, s_c)
        m_c = jnp.where(has, m_new, m_c)
        return i, s_c, m_c, strictly_better(s_c, m_c)

    i, s_c, m_c, _ = lax.while_loop(
        lambda state: jnp.any(state[3]), body, (i0, s0, m0, strictly_better(s0, m0))
    )
    return s_c, m_c, i


def best_by_index(s, m, idx, *, wide: bool):
    """Exact best ``(s, m, idx)`` of flat candidates (``s = -1``: none), ties -> lowest ``idx``.

    As :func:`exact_best`, for candidates whose indices ``idx`` are not in
    order (``idx`` may repeat only with equal ``(s, m)``); with ``m = 1``
    (no RAC) the first step is already exact.
    """
    big = jnp.int32(INVALID_INDEX)

    def value(r):
        hit = idx == r
        return jnp.max(jnp.where(hit, s, -1)), jnp.max(jnp.where(hit, m, 1))

    def strictly_better(s_c, m_c):
        gt, _ = compare(s, m, s_c, m_c, wide=wide)
        return jnp.min(jnp.where(gt & (s >= 0), idx, big))

    def body(state):
        _, _, _, nxt = state
        s_c, m_c = value(nxt)
        return nxt, s_c, m_c, strictly_better(s_c, m_c)

    key = s.astype(jnp.float32) / m.astype(jnp.float32)
    k_max = jnp.max(key)
    r0 = jnp.min(jnp.where(key >= k_max - jnp.abs(k_max) * jnp.float32(CANDIDATE_SLACK), idx, big))
    s0, m0 = value(r0)
    r, s_c, m_c, _ = lax.while_loop(
        lambda st: st[3] != big, body, (r0, s0, m0, strictly_better(s0, m0))
    )
    return s_c, m_c, r


# --------------------------------------------------------------------------- top-k


NO_CANDIDATE = (-1, 1, INVALID_INDEX)  #: the Flash "no candidate" triple (padding)


def tree_best(cand, *, wide: bool = False, before=None):
    """Best candidate along the last axis (length a power of two) by pairwise halving.

    ``cand``: a tuple of fields, the last one the reference index; ``before``
    as for :func:`keep_better`.
    """
    before = _comparison(before, wide)
    while cand[0].shape[-1] > 1:
        h = cand[0].shape[-1] // 2
        lo = tuple(x[..., :h] for x in cand)
        hi = tuple(x[..., h:] for x in cand)
        take_lo = before(lo, hi)
        cand = tuple(jnp.where(take_lo, x, y) for x, y in zip(lo, hi, strict=True))
    return tuple(x[..., 0] for x in cand)


def top_k(cand, k: int, *, wide: bool = False, before=None, worst=NO_CANDIDATE):
    """The ``k`` best of flat candidates (length a power of two) in rank order, each ``(k,)``.

    Removes the winner round by round (its first field set to that of
    ``worst``, the "no candidate" of the ranking, which ranks it after every
    real candidate); the rounds are a
    ``fori_loop`` (one traced body), so compile time does not grow with ``k``.
    ``before`` as for :func:`keep_better`.
    """
    before = _comparison(before, wide)
    first, *rest = cand
    out = tuple(jnp.full((k,), w, x.dtype) for x, w in zip(cand, worst, strict=True))
    removed = jnp.asarray(worst[0], first.dtype)

    def round_(r, state):
        first, out = state
        best = tree_best((first, *rest), before=before)
        out = tuple(o.at[r].set(b) for o, b in zip(out, best, strict=True))
        return jnp.where(rest[-1] == best[-1], removed, first), out

    _, out = lax.fori_loop(0, k, round_, (first, out))
    return out


def pad_pow2(cand, fill=NO_CANDIDATE):
    """Flat candidates padded with ``fill`` (default ``(-1, 1, INVALID_INDEX)``) to a
    power-of-two length."""
    n = cand[0].shape[-1]
    extra = next_pow2(n) - n
    if extra == 0:
        return cand
    return tuple(
        jnp.concatenate([x, jnp.full((extra,), f, x.dtype)])
        for x, f in zip(cand, fill, strict=True)
    )


def merge_top_k(best, cand, *, k: int, wide: bool = False, before=None, worst=NO_CANDIDATE):
    """One query's running top-k ``best`` (each ``(k,)``) merged with flat candidates.

    ``before`` and ``worst`` as for :func:`top_k`.
    """
    options = {"wide": wide, "before": before, "worst": worst}
    new = top_k(pad_pow2(cand, worst), k, **options)
    merged = pad_pow2(tuple(jnp.concatenate([x, y]) for x, y in zip(best, new, strict=True)), worst)
    return top_k(merged, k, **options)


def merge_sorted(lists, k: int, *, wide: bool):
    """Exact ``D``-way merge of ranked lists: fields ``(D, n_q, k)`` -> global top ``k``.

    ``lists`` are triples ``(s, m, idx)`` plus any extra fields carried along
    (e.g. the float32 scores), each list in exact rank order. Round ``r``
    compares the ``D`` heads with :func:`better` and advances the winning
    list; ties go to the lower index, and between equal entries to the lower
    list. Returns each field ``(n_q, k)``.
    """
    n_dev, n_q, _ = lists[0].shape
    fields = tuple(jnp.moveaxis(x, 0, 1) for x in lists)  # (n_q, D, k)
    sentinel = (-1, 1, INVALID_INDEX) + (0,) * (len(fields) - 3)

    def round_(r, state):
        ptr, out = state
        heads = []
        for x, fill in zip(fields, sentinel, strict=True):
            h = jnp.take_along_axis(x, jnp.minimum(ptr, k - 1)[:, :, None], axis=2)[:, :, 0]
            heads.append(jnp.where(ptr < k, h, jnp.asarray(fill, x.dtype)))
        best = tuple(h[:, 0] for h in heads)
        best_d = jnp.zeros((n_q,), jnp.int32)
        for d in range(1, n_dev):
            cand = tuple(h[:, d] for h in heads)
            take = better(cand[:3], best[:3], wide=wide)
            best = tuple(jnp.where(take, a, b) for a, b in zip(cand, best, strict=True))
            best_d = jnp.where(take, d, best_d)
        ptr = ptr + (jnp.arange(n_dev, dtype=jnp.int32)[None, :] == best_d[:, None]).astype(
            jnp.int32
        )
        out = tuple(o.at[:, r].set(b) for o, b in zip(out, best, strict=True))
        return ptr, out

    out0 = tuple(jnp.zeros((n_q, k), x.dtype) for x in fields)
    _, out = lax.fori_loop(0, k, round_, (jnp.zeros((n_q, n_dev), jnp.int32), out0))
    return out


merge_sorted_jit = jax.jit(merge_sorted, static_argnames=("k", "wide"))


# --------------------------------------------------------------------------- host twins


def host_scores(s, m, q_pop, *, rac: bool) -> np.ndarray:
    """numpy twin of :func:`scores` (the same float32 operations, bit-identical)."""
    score = np.asarray(s, np.float32)
    if not rac:
        return score
    q = np.asarray(q_pop, np.float32).reshape((-1,) + (1,) * (score.ndim - 1))
    return q * score / np.asarray(m, np.float32)


def host_rank(s, m, idx, k: int):
    """The ``k`` best of numpy candidates in rank order: ``(s, m, idx)`` int64 arrays.

    Ranks by float64 ``s / m`` (exact, module docstring), ties -> lower ``idx``.
    """
    s, m, idx = (np.asarray(x, np.int64) for x in (s, m, idx))
    order = np.lexsort((idx, -(s / m)))[:k]
    return s[order], m[order], idx[order]


def host_better(a, b):
    """numpy/Python twin of :func:`better`: ``a = (s, m, i)`` ranks before ``b``.

    Works on Python ints (exact) and on int64 numpy arrays (elementwise).
    """
    x, y = a[0] * b[1], b[0] * a[1]
    return (x > y) | ((x == y) & (a[2] < b[2]))


def host_merge_best(best, new):
    """numpy twin of :func:`keep_better`: the better of two triple arrays, elementwise.

    ``best`` may be None (nothing yet); int64 cross-multiplication, ties ->
    lower index.
    """
    s, m, idx = (np.asarray(x, np.int64) for x in new)
    if best is None:
        return s, m, idx
    b_s, b_m, b_idx = (np.asarray(x, np.int64) for x in best)
    take = host_better((s, m, idx), (b_s, b_m, b_idx))
    return np.where(take, s, b_s), np.where(take, m, b_m), np.where(take, idx, b_idx)
