"""Primitive categories and connectivity (thesis §4.3–4.4).

* **Categories** (eq. 4.1–4.3): the maximum-velocity feature ψ^vel(θ) = max_t |Φ̇_t μ_w| + n·std
  of each ProMP's velocity distribution; a primitive belongs to category C_i iff some DoF of
  dof(C_i) has ψ_d > ε_i.  Multi-label: a primitive may belong to several categories or none.
* **Transition overlap** (§4.4): per DoF, the interval c ± n·s at the end (z = 1) of θ_i and at
  the start (z = 0) of θ_j; overlap(θ_i, θ_j) = min over the DoFs of the shared categories of
  |intersection| / |end interval of θ_i|.  Pairs that share no category are not subject to the
  requirement (always connectible; NaN in the overlap matrix).
* **Threshold** ε = α · min overlap over the consecutive pairs observed in the demonstrations, so
  every observed transition stays connectible; Con→(θ) and Con←(θ) follow.

::

    from pgm.connectivity import primitive_connectivity
    pc = primitive_connectivity(library, sequences, {"arm": [0, 1, 2, 3, 4, 5, 6], "hand": [7]})
    pc.categories["close"]        # frozenset({'hand'})
    pc.connectivity.con_next("home", pc.names)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from .errors import DataError

DTYPE = torch.float64


@dataclass(frozen=True)
class Connectivity:
    """Which primitive may follow which: ``successors[a]`` = Con→(a) (§4.4).

    ``successors=None`` means unrestricted (every pair connectible).  Terminals that are not
    keys are unrestricted too (symbols that are not primitives of the library).
    """

    successors: Mapping[str, frozenset] | None = None

    def connectible(self, a: str, b: str) -> bool:
        if self.successors is None or a not in self.successors or b not in self.successors:
            return True
        return b in self.successors[a]

    def con_next(self, a: str, universe: Sequence[str]) -> frozenset:
        """Con→(a) within ``universe``."""
        return frozenset(b for b in universe if self.connectible(a, b))

    def con_prev(self, b: str, universe: Sequence[str]) -> frozenset:
        """Con←(b) within ``universe``."""
        return frozenset(a for a in universe if self.connectible(a, b))


UNRESTRICTED = Connectivity(None)


def velocity_features(promps, n_std: float = 2.0, duration: float = 1.0, n_points: int = 200) -> torch.Tensor:
    """ψ^vel for each ProMP (eq. 4.2): (K, D) float64, via ``ProMP.max_velocity``."""
    promps = list(promps)
    if not promps:
        raise DataError("velocity_features needs at least one ProMP")
    return torch.stack([p.max_velocity(n_std=n_std, duration=duration, n_points=n_points).to(DTYPE)
                        for p in promps])


def _check_dofs(dof_sets: Mapping[str, Sequence[int]], n_dof: int) -> dict[str, list[int]]:
    if not dof_sets:
        raise DataError("at least one category (name -> DoF indices) is needed")
    out = {}
    for name, dofs in dof_sets.items():
        dofs = [int(d) for d in dofs]
        if not dofs or any(d < 0 or d >= n_dof for d in dofs):
            raise DataError(f"category {name!r} has DoF indices {dofs} outside 0..{n_dof - 1}")
        out[str(name)] = dofs
    return out


def assign_categories(features: torch.Tensor, dof_sets: Mapping[str, Sequence[int]],
                      thresholds: Mapping[str, float] | float | None = None,
                      relative: float = 0.25) -> tuple[list[frozenset], dict[str, float]]:
    """Multi-label categories (eq. 4.3) from ψ^vel ``features`` (K, D).

    θ_k ∈ C_i ⟺ max_{d ∈ dof(C_i)} ψ_kd > ε_i.  ``thresholds``: a mapping per category, one
    float for all, or ``None`` — then ε_i = ``relative`` · the largest ψ_kd of the category over
    all primitives (the thesis picks ε_i by hand; this is a scale-free default).
    Returns ``(categories per primitive, thresholds used)``.
    """
    features = torch.as_tensor(features, dtype=DTYPE)
    if features.ndim != 2 or not bool(torch.isfinite(features).all()):
        raise DataError("features must be a finite (K, D) array")
    dof_sets = _check_dofs(dof_sets, features.shape[1])
    eps = {}
    for name, dofs in dof_sets.items():
        if thresholds is None:
            eps[name] = relative * float(features[:, dofs].max())
        elif isinstance(thresholds, Mapping):
            if name not in thresholds:
                raise DataError(f"no threshold for category {name!r}")
            eps[name] = float(thresholds[name])
        else:
            eps[name] = float(thresholds)
    cats = []
    for k in range(features.shape[0]):
        cats.append(frozenset(name for name, dofs in dof_sets.items()
                              if float(features[k, dofs].max()) > eps[name]))
    return cats, eps


def transition_overlap(promps, categories: Sequence[frozenset], dof_sets: Mapping[str, Sequence[int]],
                       n_std: float = 2.0) -> torch.Tensor:
    """(K, K) overlap(θ_i, θ_j) (§4.4): min over the DoFs of the shared categories of
    |[c_iT ± n s_iT] ∩ [c_j1 ± n s_j1]| / |c_iT ± n s_iT|; NaN where θ_i, θ_j share no category."""
    promps = list(promps)
    k = len(promps)
    if len(categories) != k:
        raise DataError(f"{len(categories)} category sets for {k} ProMPs")
    dof_sets = _check_dofs(dof_sets, promps[0].n_dof)
    one, zero = torch.ones((), dtype=DTYPE), torch.zeros((), dtype=DTYPE)
    end_c = torch.stack([p.mean_at(one) for p in promps])                       # (K, D)
    end_s = torch.stack([p.cov_at(one).diagonal().clamp_min(0).sqrt() for p in promps])
    start_c = torch.stack([p.mean_at(zero) for p in promps])
    start_s = torch.stack([p.cov_at(zero).diagonal().clamp_min(0).sqrt() for p in promps])
    lo_i, hi_i = (end_c - n_std * end_s)[:, None, :], (end_c + n_std * end_s)[:, None, :]
    lo_j, hi_j = (start_c - n_std * start_s)[None, :, :], (start_c + n_std * start_s)[None, :, :]
    inter = (torch.minimum(hi_i, hi_j) - torch.maximum(lo_i, lo_j)).clamp_min(0)
    width = (hi_i - lo_i).clamp_min(1e-300)
    ratio = (inter / width).clamp(max=1.0)                                        # (K, K, D)
    out = torch.full((k, k), math.nan, dtype=DTYPE)
    for i in range(k):
        for j in range(k):
            shared = categories[i] & categories[j]
            if shared:
                dofs = sorted({d for c in shared for d in dof_sets[c]})
                out[i, j] = ratio[i, j, dofs].min()
    return out


def observed_pairs(sequences: Sequence[Sequence[str]], names: Sequence[str],
                   categories: Sequence[frozenset] | None = None) -> set[tuple[int, int]]:
    """Index pairs (i, j) of primitives that follow each other in ``sequences`` (pairs(D)).

    With ``categories``, a primitive is paired with the next one of each of its categories
    (transitions within a category may skip primitives of other categories, §4.3).
    """
    index = {n: i for i, n in enumerate(names)}
    pairs = set()
    for s in sequences:
        ids = []
        for sym in s:
            if sym not in index:
                raise DataError(f"sequence symbol {sym!r} is not a primitive of the library ({', '.join(names)})")
            ids.append(index[sym])
        for a, b in zip(ids, ids[1:]):
            pairs.add((a, b))
        if categories is not None:
            for pos, a in enumerate(ids):
                for c in categories[a]:
                    for b in ids[pos + 1:]:
                        if c in categories[b]:
                            pairs.add((a, b))
                            break
    return pairs


@dataclass(frozen=True)
class PrimitiveConnectivity:
    """Categories, transition overlaps, the threshold and the resulting Con sets of a library."""

    names: tuple[str, ...]
    features: torch.Tensor            # (K, D) ψ^vel
    categories: dict                  # name -> frozenset of category names
    thresholds: dict                  # category -> ε_i
    overlap: torch.Tensor             # (K, K), NaN where no category is shared
    epsilon: float                    # ε_overlap
    alpha: float
    n_std: float

    def connectible(self, a: str, b: str) -> bool:
        i, j = self.names.index(a), self.names.index(b)
        v = float(self.overlap[i, j])
        return math.isnan(v) or v >= self.epsilon

    @property
    def connectivity(self) -> Connectivity:
        """The :class:`Connectivity` (Con→ per primitive) used by the grammar search."""
        return Connectivity({a: frozenset(b for b in self.names if self.connectible(a, b)) for a in self.names})

    def con_next(self, a: str) -> frozenset:
        return frozenset(b for b in self.names if self.connectible(a, b))

    def con_prev(self, b: str) -> frozenset:
        return frozenset(a for a in self.names if self.connectible(a, b))


def primitive_connectivity(library, sequences: Sequence[Sequence[str]], dof_sets: Mapping[str, Sequence[int]],
                           *, names: Sequence[str] | None = None, thresholds=None, relative: float = 0.25,
                           n_std: float = 2.0, alpha: float = 0.95, duration: float = 1.0) -> PrimitiveConnectivity:
    """Categories (eq. 4.1–4.3), overlaps and ε = α · min over observed pairs (§4.4).

    ``library``: a :class:`pgm.promp.Library` (names from it) or a sequence of ProMPs with
    ``names``.  ``sequences``: the labelled demonstrations (primitive names).
    """
    promps = list(getattr(library, "promps", library))
    names = tuple(names if names is not None else (getattr(library, "names", None) or ()))
    if len(names) != len(promps):
        raise DataError(f"{len(names)} names for {len(promps)} primitives (give the library names)")
    if not 0 < alpha <= 1:
        raise DataError(f"alpha must be in (0, 1], got {alpha}")
    feats = velocity_features(promps, n_std=n_std, duration=duration)
    cats, eps = assign_categories(feats, dof_sets, thresholds, relative)
    ov = transition_overlap(promps, cats, dof_sets, n_std=n_std)
    pairs = observed_pairs(sequences, names, cats)
    vals = [float(ov[i, j]) for i, j in pairs if not math.isnan(float(ov[i, j]))]
    epsilon = alpha * min(vals) if vals else 0.0
    return PrimitiveConnectivity(names, feats, dict(zip(names, cats)), eps, ov, epsilon, alpha, n_std)


def plot_connectivity(pc: PrimitiveConnectivity, path, category: str | None = None) -> None:
    """Figure 4.4: the overlap matrix (row → column), cells at or above ε marked; optionally only
    the primitives of one ``category``.  Also shows ψ^vel per primitive (Figure 4.3b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = [i for i, n in enumerate(pc.names) if category is None or category in pc.categories[n]]
    names = [pc.names[i] for i in idx]
    ov = pc.overlap[idx][:, idx].numpy()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1.1, 1]})
    ax = axes[0]
    im = ax.imshow(ov, vmin=0, vmax=1, cmap="viridis")
    for r in range(len(idx)):
        for c in range(len(idx)):
            v = ov[r, c]
            txt = "–" if v != v else f"{v:.2f}"
            ok = v != v or v >= pc.epsilon
            ax.text(c, r, txt, ha="center", va="center", fontsize=7,
                    color="white" if (v == v and v < 0.5) else "black", fontweight="bold" if ok else "normal")
    ax.set_xticks(range(len(idx)), names, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(idx)), names, fontsize=7)
    ax.set_title(f"transition overlap (ε = {pc.epsilon:.2f}, n = {pc.n_std:g}, α = {pc.alpha:g})", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    ax = axes[1]
    feats = pc.features.numpy()
    for i, n in enumerate(pc.names):
        ax.plot(feats[i], marker="o", label=f"{n} {sorted(pc.categories[n])}")
    ax.set_xlabel("degree of freedom")
    ax.set_ylabel("ψ_vel (eq. 4.2)")
    ax.set_title("maximum velocity per DoF and assigned categories", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    from .io import atomic_write_figure

    atomic_write_figure(fig, path, dpi=110)  # temp + rename: never a truncated PNG
    plt.close(fig)
