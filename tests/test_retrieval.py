"""Chunked exact top-k (megaloc_sfm.retrieval) and its FAISS twin, on hand-made inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from megaloc_sfm.retrieval import BYTES_PER_SCORE, TopkStats, block_sizes, topk


def reference_topk(q, d, k, exclude=None, min_score=None):
    """Plain Python: sort every row by (score desc, index asc)."""
    S = (q.double() @ d.double().T).tolist()
    vals, idxs = [], []
    for r, row in enumerate(S):
        cand = [
            (s, j)
            for j, s in enumerate(row)
            if (exclude is None or j not in exclude[r]) and (min_score is None or s >= min_score)
        ]
        cand.sort(key=lambda t: (-t[0], t[1]))
        cand = cand[:k] + [(-math.inf, -1)] * (k - len(cand[:k]))
        vals.append([c[0] for c in cand])
        idxs.append([c[1] for c in cand])
    return torch.tensor(vals, dtype=torch.float32), torch.tensor(idxs)


@pytest.fixture
def ints():
    g = torch.Generator().manual_seed(0)
    # small integers: every dot product is exact in float32 and bfloat16, and ties abound
    q = torch.randint(-2, 3, (37, 8), generator=g).float()
    d = torch.randint(-2, 3, (53, 8), generator=g).float()
    ex = torch.randint(-1, 53, (37, 2), generator=g)
    return q, d, ex


@pytest.mark.parametrize("k", [1, 4, 17, 53])
@pytest.mark.parametrize("min_score", [None, 2.0])
def test_chunked_equals_reference(ints, k, min_score):
    q, d, ex = ints
    want_v, want_i = reference_topk(q, d, k, [set(r.tolist()) for r in ex], min_score)
    # budgets giving 1x1 blocks, odd-sized blocks, and a single block
    for budget in (3 * BYTES_PER_SCORE / 2**20, 7 * 11 * BYTES_PER_SCORE / 2**20, 512):
        for precision in ("fp32", "bf16"):
            v, i = topk(
                q, d, k, exclude=ex, min_score=min_score, memory_budget_mb=budget,
                precision=precision,
            )  # fmt: skip
            assert torch.equal(i, want_i), (budget, precision)
            assert torch.equal(v, want_v), (budget, precision)


def test_ties_keep_lowest_index_across_block_boundaries():
    d = torch.ones(10, 4)  # every score ties
    q = torch.ones(3, 4)
    for budget in (BYTES_PER_SCORE / 2**20, 3 * BYTES_PER_SCORE / 2**20, 512):
        v, i = topk(q, d, 4, exclude=torch.tensor([0, 2, -1]), memory_budget_mb=budget)
        assert i.tolist() == [[1, 2, 3, 4], [0, 1, 3, 4], [0, 1, 2, 3]]
        assert torch.all(v == 4)


def test_self_excluded_and_nearest_first():
    g = torch.Generator().manual_seed(1)
    x = torch.nn.functional.normalize(torch.randn(30, 16, generator=g), dim=1)
    v, i = topk(x, x, 5, exclude=torch.arange(30), memory_budget_mb=0.001)
    assert not (i == torch.arange(30)[:, None]).any()
    S = x @ x.T
    S.fill_diagonal_(-math.inf)
    assert torch.equal(i[:, 0], S.argmax(1))
    assert torch.all(v[:, :-1] >= v[:, 1:])


def test_min_score_leaves_missing_entries():
    q = torch.tensor([[1.0, 0.0]])
    d = torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.0, 1.0], [-1.0, 0.0]])
    v, i = topk(q, d, 4, min_score=0.5)
    assert i.tolist() == [[0, 1, -1, -1]]
    assert v[0, :2].tolist() == pytest.approx([1.0, 0.6])
    assert torch.isinf(v[0, 2:]).all()


def test_k_larger_than_database_is_clamped():
    _, i = topk(torch.ones(2, 3), torch.eye(3), 10)
    assert i.shape == (2, 3)


def test_bf16_agrees_and_falls_back_to_fp32_when_uncertain():
    g = torch.Generator().manual_seed(2)
    base = torch.nn.functional.normalize(torch.randn(300, 256, generator=g), dim=1)
    # near-duplicates: scores differ by less than bfloat16 can tell apart
    d = torch.nn.functional.normalize(
        base.repeat(3, 1) + 1e-4 * torch.randn(900, 256, generator=g), dim=1
    )
    q = base[:40]
    want_v, want_i = topk(q, d, 10)
    stats = TopkStats()
    v, i = topk(q, d, 10, precision="bf16", margin=2, stats=stats, memory_budget_mb=1)
    assert torch.equal(i, want_i)
    assert torch.allclose(v, want_v, atol=1e-6)
    assert stats.recomputed > 0  # the triple near-duplicates cannot be certified with margin 2


def test_block_sizes_respect_the_budget():
    qb, db = block_sizes(100_000, 100_000, 512)
    assert qb * db * BYTES_PER_SCORE <= 512 * 2**20
    assert block_sizes(5, 7, 512) == (5, 7)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="D"):
        topk(torch.ones(2, 3), torch.ones(2, 4), 1)


def test_faiss_flat_equals_torch(ints):
    pytest.importorskip("faiss")
    from megaloc_sfm.retrieval_faiss import faiss_topk

    q, d, ex = ints
    for k, ms in ((5, None), (20, 1.0)):
        want = topk(q, d, k, exclude=ex, min_score=ms)
        got = faiss_topk(q, d, k, exclude=ex, min_score=ms, batch=8)
        assert torch.equal(got[1], want[1])
        assert torch.equal(got[0], want[0])


def test_faiss_ivf_with_all_lists_probed_is_exact():
    pytest.importorskip("faiss")
    from megaloc_sfm.retrieval_faiss import faiss_topk

    g = torch.Generator().manual_seed(3)
    d = torch.nn.functional.normalize(torch.randn(2000, 32, generator=g), dim=1)
    q = d[:50]
    want = topk(q, d, 8, exclude=torch.arange(50))
    got = faiss_topk(q, d, 8, exclude=torch.arange(50), factory="IVF16,Flat", nprobe=16)
    assert torch.equal(got[1], want[1])
    assert torch.allclose(got[0], want[0], atol=1e-5)


def test_faiss_bad_factory_is_a_user_error():
    pytest.importorskip("faiss")
    from megaloc_sfm.errors import UserError
    from megaloc_sfm.retrieval_faiss import faiss_topk

    with pytest.raises(UserError, match="faiss-factory"):
        faiss_topk(torch.ones(2, 4), torch.ones(3, 4), 1, factory="NoSuchIndex")


def test_grouped_selection_equals_plain_selection():
    from megaloc_sfm.retrieval import _select, _select_grouped

    g = torch.Generator().manual_seed(4)
    real = torch.randn(64, 1000, generator=g)
    tied = torch.randint(0, 4, (64, 1000), generator=g).float()  # ties at the group boundary
    tail = real.clone()
    tail[:, 990:] = 5.0  # the best entries sit past the last full group of 64
    masked = real.clone()
    masked[:, 100:] = -math.inf  # fewer finite groups than k
    for scores in (real, tied, tail, masked):
        for k in (1, 7, 20):
            want, got = _select(scores, k), _select_grouped(scores, k)
            assert torch.equal(got[1], want[1])
            assert torch.equal(got[0], want[0])


def test_faiss_ivf_too_large_or_untrainable_is_a_user_error():
    pytest.importorskip("faiss")
    from megaloc_sfm.errors import UserError
    from megaloc_sfm.retrieval_faiss import faiss_topk

    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(29, 64, generator=g))
    with pytest.raises(UserError, match=r"IVF1024 needs at least 1024 database descriptors"):
        faiss_topk(d, d, 3, factory="IVF1024,Flat")
    # PQ8 (8 bits) needs 256 training points: faiss's RuntimeError becomes a UserError
    with pytest.raises(UserError, match=r"--faiss-factory 'IVF2,PQ8' cannot be built on 29"):
        faiss_topk(d, d, 3, factory="IVF2,PQ8")


# ----------------------------------------------------------------------------- bf16 certification


def _packed_band(nq: int, nd: int, lo: float, hi: float, dim: int = 256, seed: int = 5):
    """Unit queries and database vectors whose every inner product lies in ``[lo, hi]``.

    ``q_i = a u + b g_i`` and ``d_j = c u + e h_j`` with ``u`` orthogonal to the unit
    vectors ``g_i``, ``h_j``: ``q_i . d_j = a c + b e (g_i . h_j)``, and ``|g_i . h_j| <= 1``.
    A random rotation spreads every vector over all coordinates.
    """
    rng = np.random.default_rng(seed)
    rot, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
    centre, half = (lo + hi) / 2, (hi - lo) / 2

    def sphere(n: int) -> np.ndarray:
        x = rng.standard_normal((n, dim - 1))
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    e = math.sqrt(1 - centre**2)  # db: c ~ centre, e ~ sqrt(1 - centre^2)
    b = 0.9 * half / e  # a touch inside the band: float32 rounding stays within it
    a = math.sqrt(1 - b * b)
    c = centre / a
    e = math.sqrt(1 - c * c)
    q = np.hstack([np.full((nq, 1), a), b * sphere(nq)]) @ rot.T
    d = np.hstack([np.full((nd, 1), c), e * sphere(nd)]) @ rot.T
    return torch.from_numpy(q).float(), torch.from_numpy(d).float()


def _sets(idx: torch.Tensor) -> list[set[int]]:
    return [set(r) for r in idx.tolist()]


def test_bf16_scores_packed_closer_than_bf16_resolves_equal_the_fp32_sets():
    """Scores of 200 entries within 0.002 of each other: bfloat16 (a step of 2**-8 at 0.5)
    cannot order them, so no query may be certified from its bfloat16 candidates."""
    q, d = _packed_band(64, 200, 0.5, 0.502)
    exact = q.double() @ d.double().T
    assert exact.min() >= 0.5 and exact.max() <= 0.502
    for k in (1, 10):
        want_v, want_i = topk(q, d, k)
        got_v, got_i = topk(q, d, k, precision="bf16", margin=0)
        # the same partners; their order may differ by one float32 rounding step of a tie
        assert _sets(got_i) == _sets(want_i), k
        assert torch.allclose(got_v, want_v, atol=1e-6)
        # every returned score is the exact float32 one of that partner (no bf16 score)
        assert torch.allclose(got_v.double(), exact.gather(1, got_i), atol=1e-6)


def test_bf16_underestimate_within_the_tolerance_is_not_certified():
    """bfloat16 input rounding shifts a score by up to ~1e-3 (BF16_ABS_TOL) even where the
    relative allowance is nothing (scores near 0): a candidate whose exact score beats its
    bfloat16 one by 5e-4 does not prove that nothing left out is better."""
    q = torch.full((1, 4), 0.5)  # unit, and exact in bfloat16
    # unit vectors at exact inner products 0.0100 (A) and 0.0102 (X) with q, picked so that
    # bfloat16 rounding of their components loses 4.8e-4 (A) and 8.0e-4 (X) of the score
    a = [-0.761249483, 0.589829087, -0.0690319613, 0.26045239]
    x = [-0.263098806, -0.0222481452, 0.817532599, -0.511785626]
    d = torch.tensor([a, x])
    assert torch.allclose(d.double().norm(dim=1), torch.ones(2, dtype=torch.float64), atol=1e-6)
    exact = (q.double() @ d.double().T)[0]
    assert exact.tolist() == pytest.approx([0.0100, 0.0102], abs=1e-7)
    # the premise, from bfloat16 arithmetic done here: A ranks first in bfloat16
    halves = (q.bfloat16().double() @ d.bfloat16().double().T)[0]  # exact sum of the products
    assert halves[0] > halves[1]
    assert 4e-4 < exact[0] - halves[0] < 1e-3 and 4e-4 < exact[1] - halves[1] < 1e-3
    stats = TopkStats()
    v, i = topk(q, d, 1, precision="bf16", margin=0, stats=stats)
    assert i.tolist() == [[1]]  # X, as float32 says
    assert v.item() == pytest.approx(0.0102, abs=1e-6)
    assert stats.recomputed == 1


def test_bf16_fallback_keeps_the_exclusions():
    """Queries that are database entries, excluded from their own ranking: where bfloat16
    cannot decide (all scores within 2e-4 of 0.999) the float32 recomputation must exclude
    them too, although each scores 1.0 against itself."""
    g = torch.Generator().manual_seed(6)
    u = torch.nn.functional.normalize(torch.randn(256, generator=g), dim=0)
    h = torch.randn(200, 256, generator=g, dtype=torch.float64)
    h -= (h @ u.double())[:, None] * u.double()  # orthogonal to u
    h = torch.nn.functional.normalize(h, dim=1)
    d = (math.sqrt(1 - 1e-3) * u.double() + math.sqrt(1e-3) * h).float()  # d_i.d_j ~ 0.999
    q = d[:40]
    stats = TopkStats()
    v, i = topk(q, d, 5, exclude=torch.arange(40), precision="bf16", margin=0, stats=stats)
    assert stats.recomputed == 40
    assert not (i == torch.arange(40)[:, None]).any()
    want_v, want_i = topk(q, d, 5, exclude=torch.arange(40))
    assert _sets(i) == _sets(want_i)
    assert torch.allclose(v, want_v, atol=1e-6)
