"""Figures of the thesis' results, drawn from result objects and written as PNG files.

Every function draws on its own :class:`matplotlib.figure.Figure` (no pyplot, so no global
backend is chosen or changed: safe under Agg, in notebooks and in servers) and writes the file
atomically through :func:`pgm.io.atomic_write_bytes` (the format follows the file suffix, PNG by
default).

* :func:`plot_segmentation` — demonstrations coloured by primitive and each primitive's mean ± 2
  standard deviations (Figures 3.8–3.12).
* :func:`plot_segmentation_history` — active transitions and K per iteration of several
  segmentation runs, and the objective each run's method climbs.
* :func:`plot_induction` — normalised posteriors of the grammars an MH chain traversed under the
  four priors, and the reported grammar (Figures 4.6 / 4.9).
* :func:`plot_learning` — learning curves, mean ± 2 std over trials (Figures 5.2, 5.6, 5.9).
* :func:`plot_promp_shapes` — ProMPs fitted to handwriting shapes: demonstrations, samples, a
  via-point and the mean ± 2 std band.
* :func:`plot_attributed_tree` — an attributed parse tree with keywords and targets (Fig. 4.7).
* :func:`plot_segmentation_comparison` — several methods' segmentations of the same demonstrations
  as coloured bars, one panel per method (Fig. 3.9).
"""

from __future__ import annotations

import io
from pathlib import Path

import torch

from .io import atomic_write_bytes


def _figure(**kwargs):
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def _colours(n: int):
    import matplotlib

    return matplotlib.colormaps["tab10" if n <= 10 else "tab20"]


def save_figure(fig, path, dpi: int = 90) -> None:
    """Write ``fig`` to ``path`` atomically (format from the suffix, PNG without one)."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())


def plot_segmentation(demos, result, path, *, dof_names=(), n_demos: int = 4, title: str | None = None) -> None:
    """The first ``n_demos`` demonstrations coloured by primitive (2-D demonstrations as paths,
    others as the first three DoFs over time) and every primitive of ``result.library`` as mean ±
    2 std over the phase (Figures 3.8–3.12).  ``result`` provides ``library`` and
    ``segmentations`` (e.g. a ProbS result); ``dof_names`` is accepted for callers that know them
    and not drawn."""
    lib = result.library
    K = len(lib)
    D = lib.n_dof
    colours = _colours(K)
    nd = min(n_demos, len(demos))
    ncols = max(nd, min(K, 6))
    krows = -(-K // ncols)
    fig = _figure(figsize=(3.2 * ncols, 2.8 * (1 + krows)))
    axes = fig.subplots(1 + krows, ncols, squeeze=False)
    dims = list(range(min(D, 3)))
    for i in range(ncols):
        ax = axes[0, i]
        if i >= nd:
            ax.axis("off")
            continue
        x = demos[i]
        for s, e, k in result.segmentations[i]:
            e2 = min(e + 1, x.shape[0])
            if D == 2:
                ax.plot(x[s:e2, 0], x[s:e2, 1], color=colours(k % colours.N), lw=2)
            else:
                for d in dims:
                    ax.plot(range(s, e2), x[s:e2, d], color=colours(k % colours.N), lw=1.5)
            if s > 0:
                ax.plot(*(x[s, :2] if D == 2 else (s, x[s, 0])), "k|" if D != 2 else "k.", ms=8)
        ax.set_title(f"demo {i}: {len(result.segmentations[i])} segments", fontsize=9)
        if D == 2:
            ax.set_aspect("equal", adjustable="datalim")
    z = torch.linspace(0, 1, 100, dtype=torch.float64)
    for k in range(krows * ncols):
        ax = axes[1 + k // ncols, k % ncols]
        if k >= K:
            ax.axis("off")
            continue
        p = lib[k]
        m = p.mean_at(z)
        sd = p.cov_at(z).diagonal(dim1=-2, dim2=-1).sqrt()
        c = colours(k % colours.N)
        if D == 2:
            zt = torch.linspace(0, 1, 300, dtype=torch.float64)
            _tube(ax, p.mean_at(zt), p.cov_at(zt), c)
            ax.plot(m[:, 0], m[:, 1], color=c, lw=2, zorder=3)
            ax.plot(m[0, 0], m[0, 1], "ko", ms=3, zorder=4)
            ax.set_aspect("equal", adjustable="datalim")
        else:
            for d in dims:
                ax.plot(z, m[:, d], color=c, lw=1.5)
                ax.fill_between(z, m[:, d] - 2 * sd[:, d], m[:, d] + 2 * sd[:, d], color=c, alpha=0.2)
            ax.set_xlabel("phase")
        ax.set_title(f"primitive {lib.name(k)} (λ={float(lib.weights[k]):.2f})", fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def _tube(ax, mean, cov, colour, n_std: float = 2.0) -> None:
    """``n_std`` standard deviations around a 2-D mean path as one opaque tube: an ellipse of the
    per-phase covariance at every phase and the quadrilateral joining consecutive phases'
    offsets along the path's normal, all in one light shade of ``colour`` (opaque, so
    overlapping pieces do not darken each other: no wedges where the path turns)."""
    import numpy as np
    from matplotlib.collections import PatchCollection, PolyCollection
    from matplotlib.colors import to_rgb
    from matplotlib.patches import Ellipse

    shade = tuple(0.75 + 0.25 * v for v in to_rgb(colour))
    m = mean.detach().numpy()
    C = cov.detach()[:, :2, :2]
    evals, evecs = torch.linalg.eigh(C)
    evals = evals.clamp_min(0).numpy()
    evecs = evecs.numpy()
    ells = [Ellipse(tuple(m[i]), 2 * n_std * np.sqrt(evals[i, 1]), 2 * n_std * np.sqrt(evals[i, 0]),
                    angle=float(np.degrees(np.arctan2(evecs[i, 1, 1], evecs[i, 0, 1]))))
            for i in range(m.shape[0])]
    ax.add_collection(PatchCollection(ells, facecolor=shade, edgecolor="none", zorder=1))
    d = np.gradient(m, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    half = n_std * np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", n, C.numpy(), n), 0))[:, None]
    lo, hi = m - half * n, m + half * n
    quads = np.stack([lo[:-1], lo[1:], hi[1:], hi[:-1]], 1)
    ax.add_collection(PolyCollection(quads, facecolor=shade, edgecolor="none", zorder=1))
    ax.update_datalim(np.concatenate([lo, hi]))
    ax.autoscale_view()


def plot_segmentation_history(results: dict, path) -> None:
    """Active transitions per demo and K per iteration, one line per run, and for every run
    the objective its method climbs (``result.objective_trace``: ProbS' tempered evidence, the
    EM-GMM's weighted log-likelihood in weight space, ...) in a panel of its own — the methods'
    objectives are different quantities, so each is drawn on its own scale.  A result without a
    trace shows Σ log p(τ | Θ) per iteration.  ``results``: name -> a result with a ``history``."""
    fig = _figure(figsize=(4 * (2 + len(results)), 3))
    axes = fig.subplots(1, 2 + len(results), squeeze=False)[0]
    for j, (name, res) in enumerate(results.items()):
        it = [h["iteration"] for h in res.history]
        axes[0].plot(it, [h["active_transitions"] for h in res.history], "o-", label=name)
        axes[1].plot(it, [h["n_primitives"] for h in res.history], "o-", label=name)
        trace = getattr(res, "objective_trace", ())
        label, values = trace if trace else ("Σ log p(τ | Θ)", [h["log_likelihood"] for h in res.history])
        ax = axes[2 + j]
        ax.plot(range(1, len(values) + 1), values, "o-", ms=3, color=f"C{j}")
        ax.set_title(f"{name}: {label}", fontsize=8)
        ax.set_xlabel("step")
    for ax, title in zip(axes, ("active transitions per demo", "primitives K")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("iteration")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


# the panels of Figures 4.6 / 4.9: (key of the traces, label)
INDUCTION_PANELS = (("grammar-poisson", "(a) Grammar Poisson"), ("mdl", "(b) MDL"),
                    ("poisson-mdl", "(c) Poisson + MDL"), ("avg-poisson", "(d) Avg. Poisson"),
                    ("log_likelihood", "likelihood"))


def plot_induction(traces: dict, path, *, grammar_text: str = "", title: str = "") -> None:
    """Normalised posteriors exp(log p − max) of the grammars a chain traversed, one panel per
    prior and one for the likelihood, beside the reported grammar (Figures 4.6 / 4.9).

    ``traces``: per key of :data:`INDUCTION_PANELS` the log values of the accepted grammars in
    order (see :func:`pgm.inference.tasks.posterior_traces`)."""
    import numpy as np

    panels = INDUCTION_PANELS
    fig = _figure(figsize=(13, 8))
    gs = fig.add_gridspec(len(panels), 2, width_ratios=[1.5, 1])
    x = np.arange(len(traces["step"]))
    ax = None
    for k, (key, label) in enumerate(panels):
        ax = fig.add_subplot(gs[k, 0])
        v = np.asarray(traces[key], dtype=float)
        if len(v):
            ax.plot(x, np.exp(v - np.nanmax(v)), lw=1)
            ax.axvline(int(np.nanargmax(v)), ls="--", color="k", lw=0.8)
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
        if k < len(panels) - 1:
            ax.set_xticklabels([])
    ax.set_xlabel("accepted grammar index")
    ax = fig.add_subplot(gs[:, 1])
    ax.axis("off")
    ax.set_title(title, fontsize=9)
    ax.text(0, 1, grammar_text, family="monospace", fontsize=6.5, va="top")
    fig.suptitle("normalised posteriors exp(log p - max) of the traversed grammars (Figures 4.6 / 4.9)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def _band(ax, rows, label=None, color=None):
    import numpy as np

    a = np.asarray(rows, dtype=float)  # (iterations, trials)
    mu, sd = a.mean(1), a.std(1)
    x = np.arange(len(mu))
    line, = ax.plot(x, mu, label=label, color=color)
    ax.fill_between(x, mu - 2 * sd, mu + 2 * sd, alpha=0.25, color=line.get_color())


def plot_learning(result: dict, path, extra: dict | None = None) -> None:
    """Learning curves, mean ± 2 std over trials (Figures 5.2, 5.6, 5.9), from the result of
    :func:`pgm.inference.tasks.learn`; for a^n b^n also the trajectories of A's production
    probabilities (``extra``: ``params`` (iterations, trials, productions) and ``grammar``)."""
    import numpy as np

    t = result["task"]
    h = result["history"]
    if t == "anbn":
        fig = _figure(figsize=(16, 3.4))
        axes = fig.subplots(1, 4)
        _band(axes[0], h["return"])
        axes[0].set_title("average return")
        d = result["desired_length"]
        _band(axes[1], np.abs(np.asarray(h["length"]) - d))
        axes[1].set_title(f"|avg length − d|, d = {d:g}")
        _band(axes[2], h["n_c"])
        axes[2].set_title("average number of c")
        params = (extra or {}).get("params")
        if params is not None:
            for i, p in enumerate(extra["grammar"].productions):
                if p.lhs == "A":
                    _band(axes[3], params[:, :, i].numpy(), label=" ".join(p.rhs))
            axes[3].legend(fontsize=8)
        axes[3].set_title("parameters of A")
    elif t == "tictactoe":
        fig = _figure(figsize=(10, 3.4))
        axes = fig.subplots(1, 2)
        _band(axes[0], h["return"])
        axes[0].axhline(result["evaluation"]["expectimax"], ls="--", color="k", lw=1, label="expectimax")
        axes[0].legend(fontsize=8)
        axes[0].set_title("average return")
        for key in ("win", "draw", "loss"):
            _band(axes[1], h[key], label=key)
        axes[1].legend(fontsize=8)
        axes[1].set_title("fraction of games")
    else:
        fig = _figure(figsize=(8, 3.4))
        ax = fig.subplots(1, 1)
        x0 = 0
        for st in h["stages"]:
            # mean ± 2 std over the stage's boards (and trials) per iteration
            mu = np.asarray(st["return"], dtype=float).mean(1)
            sd = np.asarray(st["return_std"], dtype=float).mean(1)
            x = np.arange(x0, x0 + len(mu))
            line, = ax.plot(x, mu, label=f"{st['markers']} markers")
            ax.fill_between(x, mu - 2 * sd, mu + 2 * sd, alpha=0.25, color=line.get_color())
            x0 += len(mu)
        ax.legend(fontsize=7, ncol=4)
        ax.set_title("cleaning: average return per curriculum stage")
    for ax in fig.axes:
        ax.set_xlabel("iteration")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def plot_promp_shapes(fits: dict, path, dpi: int = 110, generator: torch.Generator | None = None) -> None:
    """Per shape (``fits``: name -> (demos, ProMP)): the 2-D demonstrations with the ProMP mean,
    five samples (drawn with ``generator``, default seed 0) and the mean conditioned on a
    via-point 1.5 std off the middle; and x(z), y(z) with the mean ± 2 std band."""
    names = list(fits)
    fig = _figure(figsize=(11, 2.9 * len(names)))
    axes = fig.subplots(len(names), 3, squeeze=False)
    g = torch.Generator().manual_seed(0) if generator is None else generator
    for row, name in enumerate(names):
        demos, p = fits[name]
        T = demos[0].shape[0]
        z = torch.linspace(0, 1, T, dtype=torch.float64)
        mean, std = p.mean(T), p.std(T)
        ax = axes[row, 0]
        for d in demos:
            ax.plot(d[:, 0], d[:, 1], color="0.6", lw=1)
        for s in p.sample(5, T, generator=g, observation_noise=False):
            ax.plot(s[:, 0], s[:, 1], color="tab:blue", lw=0.6, alpha=0.6)
        ax.plot(mean[:, 0], mean[:, 1], color="tab:blue", lw=2, label="ProMP mean")
        via = mean[T // 2] + 1.5 * std[T // 2] * torch.tensor([1.0, -1.0], dtype=torch.float64)
        cm = p.condition(0.5, via, y_cov=1e-4).mean(T)
        ax.plot(cm[:, 0], cm[:, 1], "--", color="tab:red", lw=1.5, label="conditioned")
        ax.plot(via[0], via[1], "o", color="tab:red")
        ax.set_title(f"{name}: demos, samples, via-point")
        ax.set_aspect("equal", adjustable="datalim")
        if row == 0:
            ax.legend(fontsize=7, loc="best")
        for j, label in enumerate(("x", "y")):
            ax = axes[row, j + 1]
            ax.fill_between(z, mean[:, j] - 2 * std[:, j], mean[:, j] + 2 * std[:, j], color="tab:blue", alpha=0.25,
                            label="mean ± 2 std")
            for d in demos:
                ax.plot(z, d[:, j], color="0.4", lw=0.8)
            ax.plot(z, mean[:, j], color="tab:blue", lw=1.5)
            ax.set_title(f"{name}: {label}(z) [mm]")
            ax.set_xlabel("phase z")
            if row == 0 and j == 0:
                ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    save_figure(fig, path, dpi=dpi)


def plot_attributed_tree(tree, path, *, notes: dict | None = None, title: str = "", dpi: int = 110) -> None:
    """An attributed parse tree like thesis Fig. 4.7: nonterminals as squares, terminals as
    circles, each chosen production in a dashed box with its probability beside the arrow
    from its parent (the grammar's, and in brackets the one among the alternatives the asserts
    left, where they differ), ``notes[path]`` (text, e.g. a terminal's keywords and target values) under
    the node at that path, and the produced sequence below a solid line.

    ``tree`` is a node with ``symbol``, ``children``, ``prob`` and ``is_terminal`` (e.g. a
    :class:`pgm.models.attributes.AttrNode`); it must provide ``nodes()`` yielding
    ``(path, node)`` in pre-order.  Laid out without recursion."""
    from matplotlib.patches import Rectangle

    notes = notes or {}
    items = list(tree.nodes())
    depth = {p: len(p) for p, _ in items}
    x: dict = {}
    leaves = [p for p, n in items if n.is_terminal]
    for i, p in enumerate(leaves):
        x[p] = float(i)
    for p, n in reversed(items):  # children come after their parent in pre-order
        if not n.is_terminal:
            x[p] = sum(x[p + (i,)] for i in range(len(n.children))) / len(n.children)
    height = max(depth.values()) + 1
    fig = _figure(figsize=(max(6.0, 1.7 * len(leaves)), 1.15 * (height + 2)))
    ax = fig.add_subplot(1, 1, 1)
    for p, n in items:
        yy = -depth[p]
        if not n.is_terminal:
            xs = [x[p + (i,)] for i in range(len(n.children))]
            ax.add_patch(Rectangle((min(xs) - 0.38, yy - 1.3), max(xs) - min(xs) + 0.76, 0.6, fill=False,
                                   ls="--", lw=0.8, ec="0.45"))
            ax.annotate("", xy=(sum(xs) / len(xs), yy - 0.7), xytext=(x[p], yy - 0.18),
                        arrowprops=dict(arrowstyle="->", lw=0.9, color="0.3"))
            label = f"{getattr(n, 'grammar_prob', n.prob):.2f}"
            if abs(getattr(n, "grammar_prob", n.prob) - n.prob) > 1e-9:
                label += f" ({n.prob:.2f} given the asserts)"
            ax.text(x[p] + 0.06, yy - 0.48, label, fontsize=8, color="tab:blue")
        marker = "o" if n.is_terminal else "s"
        ax.plot([x[p]], [yy], marker, ms=34 if not n.is_terminal else 36, mfc="white",
                mec="tab:green" if n.is_terminal else "black", mew=1.4)
        ax.text(x[p], yy, n.symbol, ha="center", va="center", fontsize=7)
        if p in notes:
            ax.text(x[p], yy - 0.3, notes[p], ha="center", va="top", fontsize=7, color="tab:red")
    base = -height - 0.6
    ax.axhline(base + 0.35, color="black", lw=1.2)
    by_path = dict(items)
    for i, p in enumerate(leaves):
        ax.text(float(i), base - 0.1, by_path[p].symbol, ha="center", va="center", fontsize=8,
                bbox=dict(boxstyle="round", fc="0.93", ec="0.5"))
    ax.set_xlim(-0.8, len(leaves) - 0.2)
    ax.set_ylim(base - 0.6, 0.6)
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, dpi=dpi)


def plot_segmentation_comparison(segmentations: dict, path, *, n_samples=None, n_demos: int = 6,
                                 title: str | None = None) -> None:
    """Several methods' segmentations of the same demonstrations side by side (Fig. 3.9): one
    panel per method (``segmentations``: name -> per demo ``[(start, stop, k), ...]``), one row
    per demonstration (the first ``n_demos``), each segment a bar coloured by its primitive
    (colours are per panel: the same colour within a panel is the same primitive)."""
    names = list(segmentations)
    fig = _figure(figsize=(3.2 * len(names), 0.45 * n_demos + 1.2))
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names):
        segs = list(segmentations[name])[:n_demos]
        K = 1 + max((int(k) for seg in segs for _, _, k in seg), default=0)
        shown = len({int(k) for seg in segs for _, _, k in seg})
        colours = _colours(K)
        for row, seg in enumerate(segs):
            for s, e, k in seg:
                ax.barh(row, int(e) - int(s), left=int(s), height=0.8, color=colours(int(k) % colours.N),
                        edgecolor="white", linewidth=0.4)
        ax.set_yticks(range(len(segs)))
        ax.set_yticklabels([f"demo {i}" for i in range(len(segs))], fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("time step", fontsize=8)
        ax.set_title(f"{name} ({shown} in these rows)", fontsize=9)
        if n_samples is not None:
            ax.set_xlim(0, max(int(n) for n in list(n_samples)[:n_demos]))
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def plot_transition_sequence(demos, trajectory, boundaries, sequence, path, *, unconditioned=None, title: str = "",
                             dpi: int = 100) -> None:
    """A sequence produced by a transition table (2-D data): left the demonstrations (grey), right
    the produced ``trajectory (T, 2)`` coloured by primitive (``sequence``, cut at ``boundaries``)
    with the unconditioned library means (``unconditioned``: list of ``(T_k, 2)``, dashed)."""
    fig = _figure(figsize=(10, 3.6))
    a, b = fig.subplots(1, 2)
    for d in demos:
        a.plot(d[:, 0], d[:, 1], color="0.55", lw=0.8)
    a.set_title(f"{len(demos)} demonstrations")
    names = list(dict.fromkeys(sequence))
    col = _colours(len(names))
    edges = [0] + [int(v) for v in boundaries] + [trajectory.shape[0] - 1]
    for k, name in enumerate(sequence):
        piece = trajectory[edges[k]: edges[k + 1] + 1]
        b.plot(piece[:, 0], piece[:, 1], color=col(names.index(name)), lw=2.2,
               label=name if name not in sequence[:k] else None)
        b.plot(piece[0, 0], piece[0, 1], "k|", ms=9)
    for m in unconditioned or ():
        b.plot(m[:, 0], m[:, 1], "--", color="0.5", lw=0.8)
    b.set_title(title or " ".join(sequence))
    b.legend(fontsize=7, loc="best")
    for ax in (a, b):
        ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    save_figure(fig, path, dpi=dpi)
