"""Drawing parse trees like thesis Figure 4.7, and EM curves.

:func:`plot_tree` draws nonterminals as squares and terminals as circles; the children of each
node (the production it chose) sit in a dashed rectangle, joined to the parent by an arrow
labelled with the production's probability; a solid line separates the final sequence (the
tree's leaves, in order) from the producing tree.  Trees with more than
:data:`DETAILED_MAX_NODES` nodes are drawn compactly (edges as lines, nodes as dots) on a figure
of bounded size; layout and drawing are iterative, so any depth works.  matplotlib is imported
lazily (Agg backend).
"""

from __future__ import annotations

from pathlib import Path

from .tree import Tree


def _layout(tree: Tree):
    """The nodes in pre-order as parallel lists, without recursion (any depth).

    Returns ``(x, y, labels, is_tree, parent)``: leaves spread left to right one unit apart,
    each parent centred over its children, ``y = -depth``; ``parent[i]`` is the index of node
    ``i``'s parent (-1 for the root)."""
    xs: list[float] = []
    ys: list[float] = []
    labels: list[str] = []
    is_tree: list[bool] = []
    parent: list[int] = []
    kids: list[list[int]] = []
    stack: list = [(tree, -1, 0)]
    while stack:
        node, par, depth = stack.pop()
        i = len(xs)
        xs.append(0.0)
        ys.append(-float(depth))
        parent.append(par)
        kids.append([])
        if par >= 0:
            kids[par].append(i)
        if isinstance(node, Tree):
            labels.append(node.label)
            is_tree.append(True)
            stack.extend((c, i, depth + 1) for c in reversed(node.children))
        else:
            labels.append(node)
            is_tree.append(False)
    leaf = 0.0
    for i in range(len(xs)):  # pre-order visits leaves left to right
        if not is_tree[i]:
            xs[i] = leaf
            leaf += 1.0
    for i in range(len(xs) - 1, -1, -1):  # children have larger pre-order indices
        if is_tree[i]:
            xs[i] = sum(xs[c] for c in kids[i]) / len(kids[i])
    return xs, ys, labels, is_tree, parent


#: trees with more nodes than this are drawn in a compact style (lines and dots, no per-node
#: patches or labels) on a figure of bounded size
DETAILED_MAX_NODES = 400
#: the largest figure side in inches, detailed / compact style (matplotlib's renderer refuses
#: images above 2**16 pixels a side; a compact drawing needs no more than a poster)
MAX_INCHES = 60.0
COMPACT_MAX_INCHES = 20.0


def _save(fig, path) -> None:
    """Write through :func:`pgm.io.atomic_write_figure`: rendered in memory, then written
    atomically to a regular file (FIFOs and devices refused, symlinks followed, umask kept)."""
    from .io import atomic_write_figure
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_figure(fig, path, dpi=150, bbox_inches="tight")


def plot_tree(tree: Tree, grammar=None, *, path=None, title: str | None = None, ax=None):
    """Draw ``tree`` (a :class:`~pgm.tree.Tree`) in the style of thesis Figure 4.7.

    ``grammar`` supplies the production probabilities printed next to each arrow (omitted
    without it).  Writes a PNG to ``path`` if given; returns the matplotlib figure.
    """
    import matplotlib

    if ax is None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, FancyArrowPatch, Rectangle

    xs, ys, labels, is_tree, parent = _layout(tree)
    leaves = [labels[i] for i in range(len(xs)) if not is_tree[i]]
    depth = max(-y for y in ys)
    width = max(len(leaves), 1)
    own = ax is None
    detailed = len(xs) <= DETAILED_MAX_NODES
    if own:
        cap = MAX_INCHES if detailed else COMPACT_MAX_INCHES
        fig, ax = plt.subplots(figsize=(min(cap, max(4.0, 1.25 * width + 1.0)), min(cap, 1.2 * (depth + 3))))
    else:
        fig = ax.figure
    r = 0.22
    kids: dict[int, list[int]] = {}
    for i, par in enumerate(parent):
        if par >= 0:
            kids.setdefault(par, []).append(i)
    if not detailed:
        from matplotlib.collections import LineCollection

        segs = [((xs[par], ys[par]), (xs[i], ys[i])) for i, par in enumerate(parent) if par >= 0]
        ax.add_collection(LineCollection(segs, colors="gray", linewidths=0.5))
        for flag, colour, marker in ((True, "#cfe2f3", "s"), (False, "#fde3c8", "o")):
            pts = [(xs[i], ys[i]) for i in range(len(xs)) if is_tree[i] == flag]
            if pts:
                ax.scatter(*zip(*pts), s=6, marker=marker, c=colour, edgecolors="black", linewidths=0.3, zorder=3)
    for i in range(len(xs) if detailed else 0):
        x, y = xs[i], ys[i]
        if not is_tree[i]:
            ax.add_patch(Circle((x, y), r, facecolor="#fde3c8", edgecolor="black", lw=1.0, zorder=3))
            ax.text(x, y - r - 0.08, labels[i], ha="center", va="top", fontsize=8, zorder=4)
        else:  # a square, widened to hold its label
            half = max(r, 0.045 * len(labels[i]) + 0.06)
            ax.add_patch(Rectangle((x - half, y - r), 2 * half, 2 * r, facecolor="#cfe2f3",
                                   edgecolor="black", lw=1.0, zorder=3))
            ax.text(x, y, labels[i], ha="center", va="center", fontsize=7, zorder=4)
    for i, ch in (kids.items() if detailed else ()):
        x, y = xs[i], ys[i]
        x0, x1 = min(xs[c] for c in ch) - 0.42, max(xs[c] for c in ch) + 0.42
        cy = ys[ch[0]]
        ax.add_patch(Rectangle((x0, cy - 0.5), x1 - x0, 0.5 + r + 0.12, fill=False, ls="--",
                               edgecolor="gray", lw=0.8, zorder=1))
        top = cy + r + 0.12
        ax.add_patch(FancyArrowPatch((x, y - r), (x, top), arrowstyle="-|>", mutation_scale=9,
                                     color="black", lw=0.9, zorder=2))
        if grammar is not None:
            p = grammar.prob(labels[i], tuple(labels[c] for c in ch))
            ax.text(x + 0.06, (y - r + top) / 2, f"{p:.2f}", ha="left", va="center", fontsize=8,
                    color="#a61c00", zorder=4)
    # The final sequence below a solid line.
    line_y = -depth - 0.95
    ax.plot([-0.6, width - 0.4], [line_y, line_y], color="black", lw=1.5)
    seq_y = line_y - 0.55
    if detailed:
        for i, word in enumerate(leaves):
            ax.add_patch(Circle((i, seq_y), r, facecolor="#fde3c8", edgecolor="black", lw=1.0))
            ax.text(i, seq_y - r - 0.08, word, ha="center", va="top", fontsize=8)
    else:
        ax.scatter(range(len(leaves)), [seq_y] * len(leaves), s=6, c="#fde3c8", edgecolors="black", linewidths=0.3)
    ax.set_xlim(-0.9, width - 0.1)
    ax.set_ylim(seq_y - 0.9, 0.6)
    ax.set_aspect("equal" if detailed else "auto")
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=10)
    if path is not None:
        _save(fig, path)
        if own:
            plt.close(fig)
    return fig


def plot_em_history(histories: dict, *, path=None, reference: dict | None = None):
    """Log-likelihood per EM iteration, one panel per named history (``{name: [ll, ...]}``);
    ``reference[name]`` (optional) is drawn as a dashed line, e.g. the true grammar's value."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(histories), figsize=(3.6 * len(histories), 3.0), squeeze=False)
    for ax, (name, hist) in zip(axes[0], histories.items()):
        ax.plot(range(len(hist)), hist, marker="o", ms=3, label="inside-outside")
        if reference and name in reference:
            ax.axhline(reference[name], ls="--", color="gray", lw=1, label="true grammar")
            ax.legend(fontsize=7, loc="lower right")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("EM iteration")
        ax.set_ylabel("log-likelihood")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    if path is not None:
        _save(fig, path)
        plt.close(fig)
    return fig
