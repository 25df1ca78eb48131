"""Samplers shared by the datasets: quadruplets from covisibility graphs and hard-place batches.

A :class:`CovisGraph` holds the images of one scene (a COLMAP reconstruction,
a posed scan) and which pairs of them see the same thing. A quadruplet is a
clique of ``per_place`` images (every pair overlaps); two quadruplets of one
sub-batch never overlap (no image of one is a neighbour of, or equal to, an
image of the other), so they are distinct classes of the loss.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .datasets.base import DatasetError, ImageRef, TrainSource


@dataclass
class CovisGraph:
    """Images of one scene and their overlap graph.

    ``neighbours[i]`` is the set of images overlapping image ``i`` (never ``i``
    itself). ``key`` names the physical place: graphs with the same key (e.g.
    two scans of one room, in unrelated coordinate frames) are never drawn
    into one sub-batch together.
    """

    refs: list[ImageRef]
    neighbours: list[set[int]]
    key: str = ""
    _degrees: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_adjacency(cls, refs: list[ImageRef], adj: np.ndarray | object, key: str = ""):
        """Build from a symmetric boolean adjacency (dense ``[N, N]`` or scipy sparse)."""
        import scipy.sparse as sp

        csr = sp.csr_matrix(adj)
        csr.setdiag(False)
        csr.eliminate_zeros()
        nbrs = [
            set(csr.indices[csr.indptr[i] : csr.indptr[i + 1]].tolist()) for i in range(len(refs))
        ]
        return cls(refs, nbrs, key)

    def degrees(self) -> np.ndarray:
        if self._degrees is None:
            self._degrees = np.array([len(n) for n in self.neighbours])
        return self._degrees

    def components(self) -> list[CovisGraph]:
        """The connected components as separate graphs (keys ``{key}#{index}``)."""
        import scipy.sparse as sp
        from scipy.sparse.csgraph import connected_components

        n = len(self.refs)
        rows = [i for i in range(n) for _ in self.neighbours[i]]
        cols = [j for i in range(n) for j in self.neighbours[i]]
        adj = sp.csr_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(n, n))
        count, labels = connected_components(adj, directed=False)
        out = []
        for c in range(count):
            idx = np.flatnonzero(labels == c).tolist()
            remap = {old: new for new, old in enumerate(idx)}
            nbrs = [{remap[j] for j in self.neighbours[i]} for i in idx]
            out.append(CovisGraph([self.refs[i] for i in idx], nbrs, f"{self.key}#{c}"))
        return out

    def can_hold(self, per_place: int) -> bool:
        """Whether some image has enough neighbours to start a clique of ``per_place``."""
        return bool(len(self.refs) >= per_place and (self.degrees() >= per_place - 1).any())

    def sample_clique(
        self, rng: np.random.Generator, size: int, banned: set[int], tries: int = 30
    ) -> list[int] | None:
        """A random clique of ``size`` images avoiding ``banned`` (None after ``tries`` tries)."""
        eligible = np.flatnonzero(self.degrees() >= size - 1)
        starts = [int(s) for s in eligible if int(s) not in banned]
        if not starts:
            return None
        for _ in range(tries):
            clique = [starts[rng.integers(len(starts))]]
            cand = self.neighbours[clique[0]] - banned
            while len(clique) < size and cand:
                pool = sorted(cand)
                nxt = pool[rng.integers(len(pool))]
                clique.append(nxt)
                cand = cand & self.neighbours[nxt]
            if len(clique) == size:
                return clique
        return None


def sample_cliques(
    rng: np.random.Generator,
    graphs: list[CovisGraph],
    places: int,
    per_place: int,
    attempts: int = 8,
) -> list[list[ImageRef]]:
    """``places`` non-overlapping quadruplets (cliques of ``per_place``), one class each.

    Graphs are visited in random order, one quadruplet each, then again while
    places are missing: a graph gives further quadruplets only from images
    that overlap none already drawn from it. At most one graph per ``key``.
    A draw that falls short is made again, up to ``attempts`` times.
    """
    usable = [g for g in graphs if g.can_hold(per_place)]
    best = 0
    for _ in range(attempts):
        out = _draw_cliques(rng, usable, places, per_place)
        if len(out) == places:
            return out
        best = max(best, len(out))
    raise DatasetError(
        f"could only draw {best} non-overlapping groups of {per_place} mutually "
        f"overlapping images from {len(usable)} scene(s), {places} are needed; add scenes "
        "or lower train.places_per_batch"
    )


def _draw_cliques(
    rng: np.random.Generator, usable: list[CovisGraph], places: int, per_place: int
) -> list[list[ImageRef]]:
    order = rng.permutation(len(usable)).tolist()
    chosen: list[int] = []
    keys: set[str] = set()
    for i in order:
        key = usable[i].key or f"#{i}"
        if key not in keys:
            keys.add(key)
            chosen.append(i)
    banned: dict[int, set[int]] = {i: set() for i in chosen}
    out: list[list[ImageRef]] = []
    active = list(chosen)
    while len(out) < places and active:
        still = []
        for i in active:
            if len(out) == places:
                break
            g = usable[i]
            clique = g.sample_clique(rng, per_place, banned[i])
            if clique is None:
                continue
            out.append([g.refs[j] for j in clique])
            for j in clique:
                banned[i].add(j)
                banned[i] |= g.neighbours[j]
            still.append(i)
        active = still
    return out


def hard_place_batch(
    rng: np.random.Generator,
    descriptors: np.ndarray,
    positions: np.ndarray,
    places: int,
    min_distance: float,
    pool: int = 4,
) -> list[int]:
    """Indices of ``places`` similar-looking but geographically separate places.

    In the spirit of CliqueMining: start from a random place, then repeatedly
    add one of the ``pool`` places most similar (cosine of ``descriptors``
    ``[N, D]``, unit-norm) to the places chosen so far, among those at least
    ``min_distance`` (same units as ``positions`` ``[N, 2]``) from every chosen
    place. Falls back to random far-away places when the similar ones run out.
    """
    n = len(descriptors)
    chosen = [int(rng.integers(n))]
    alive = np.ones(n, bool)
    sim_sum = np.zeros(n, np.float64)
    while len(chosen) < places:
        last = chosen[-1]
        far = np.linalg.norm(positions - positions[last], axis=1) >= min_distance
        alive &= far
        alive[last] = False
        if not alive.any():
            raise DatasetError(
                f"only {len(chosen)} places are {min_distance} m apart from each other; "
                f"{places} are needed in a batch"
            )
        sim_sum += descriptors @ descriptors[last]
        cand = np.flatnonzero(alive)
        top = cand[np.argsort(-sim_sum[cand], kind="stable")[:pool]]
        chosen.append(int(top[rng.integers(len(top))]))
    return chosen


__all__ = ["CovisGraph", "hard_place_batch", "sample_cliques"]


class GraphSource(TrainSource):
    """Quadruplets drawn as cliques of overlap graphs (one graph per scene or model).

    Subclasses set ``name`` and ``too_sparse``: the end of the message raised
    when no graph holds a clique of ``per_place`` images.
    """

    too_sparse = "images that pairwise overlap"

    def __init__(self, graphs: list[CovisGraph]) -> None:
        self.graphs = graphs

    @property
    def num_places(self) -> int:
        return len(self.graphs)

    def check(self, places: int, per_place: int) -> None:
        """Refuse, before training, a source that cannot give ``places`` quadruplets: a
        trial draw (a fixed seed) must succeed, or the draws of the run would fail."""
        if not any(g.can_hold(per_place) for g in self.graphs):
            raise DatasetError(f"no {self.name} graph has {per_place} {self.too_sparse}")
        try:
            sample_cliques(np.random.default_rng(0), self.graphs, places, per_place)
        except DatasetError as err:
            raise DatasetError(f"dataset '{self.name}': {err}") from None

    def sample(self, rng: np.random.Generator, places: int, per_place: int) -> list[list[ImageRef]]:
        return sample_cliques(rng, self.graphs, places, per_place)
