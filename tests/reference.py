"""The independent numpy / Fraction reference that the kernel tests compare against.

Plain Python loops over exact rationals, sharing no code with flash_jax: the
dense kernel, the transposed index and the hybrid choice are all checked
against these answers.
"""

from fractions import Fraction

import numpy as np


def unpack(packed):
    """``uint32 (n, words)`` -> int64 0/1 ``(n, words * 32)``, LSB first (bits.py order)."""
    little = np.ascontiguousarray(packed, dtype="<u4")
    return np.unpackbits(little.view(np.uint8), axis=1, bitorder="little").astype(np.int64)


def reference_match(queries, refs, *, rac, k=1):
    """Exact top-k by Fraction scores, ties -> lowest index.

    Returns ``(idx, S, M, q_pop)``: int arrays ``(n_query, k)`` of the winners'
    indices, overlaps and RAC denominators (1 without RAC), and ``|Q|``.
    """
    qb, rb = unpack(queries), unpack(refs)
    overlaps = qb @ rb.T
    q_pop, r_pop = qb.sum(1), rb.sum(1)
    out_idx, out_s, out_m = [], [], []
    for qi in range(len(queries)):
        keys = []
        for ri in range(len(refs)):
            s = int(overlaps[qi, ri])
            m = max(int(r_pop[ri]), int(q_pop[qi]), 1) if rac else 1
            keys.append((-Fraction(s, m), ri, s, m))
        keys.sort()
        top = keys[:k]
        out_idx.append([t[1] for t in top])
        out_s.append([t[2] for t in top])
        out_m.append([t[3] for t in top])
    return np.array(out_idx), np.array(out_s), np.array(out_m), q_pop


def reference_top1(queries, refs, *, rac):
    """Exact best match: ``(indices int32, scores float32)``, scores as flash_match gives them.

    The score is ``S_w = |Q| * S / M`` in float32 (``S`` without RAC).
    """
    idx, s, m, q_pop = reference_match(queries, refs, rac=rac)
    idx, s, m = idx[:, 0], s[:, 0], m[:, 0]
    if rac:
        score = q_pop.astype(np.float32) * s.astype(np.float32) / m.astype(np.float32)
    else:
        score = s.astype(np.float32)
    return idx.astype(np.int32), score.astype(np.float32)
