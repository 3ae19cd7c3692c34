"""Drawing parse trees like thesis Figure 4.7, and EM curves.

:func:`plot_tree` draws nonterminals as squares and terminals as circles; the children of each
node (the production it chose) sit in a dashed rectangle, joined to the parent by an arrow
labelled with the production's probability; a solid line separates the final sequence (the
tree's leaves, in order) from the producing tree.  matplotlib is imported lazily (Agg backend).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .tree import Tree


def _layout(tree: Tree):
    """x, y of every node: leaves spread left to right, parents centred over their children."""
    pos: dict[tuple, tuple[float, float]] = {}
    counter = [0.0]

    def place(node, path, depth):
        if isinstance(node, Tree):
            xs = [place(c, path + (i,), depth + 1) for i, c in enumerate(node.children)]
            x = sum(xs) / len(xs)
        else:
            x = counter[0]
            counter[0] += 1.0
        pos[path] = (x, -float(depth))
        return x

    place(tree, (), 0)
    return pos


def _save(fig, path) -> None:
    """Write atomically (temp file + rename) so a failed write leaves no broken PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=path.suffix or ".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=150, bbox_inches="tight")
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a figure is an ordinary readable file
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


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

    pos = _layout(tree)
    leaves = tree.leaves()
    depth = max(-y for _, y in pos.values())
    width = max(len(leaves), 1)
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(max(4.0, 1.25 * width + 1.0), 1.2 * (depth + 3)))
    else:
        fig = ax.figure
    r = 0.22
    nodes = {pth: node for pth, node in tree.subtrees()}

    def label_of(pth):
        node = nodes.get(pth)
        return node.label if node is not None else _leaf(tree, pth)

    for pth, (x, y) in pos.items():
        node = nodes.get(pth)
        if node is None:
            ax.add_patch(Circle((x, y), r, facecolor="#fde3c8", edgecolor="black", lw=1.0, zorder=3))
            ax.text(x, y - r - 0.08, label_of(pth), ha="center", va="top", fontsize=8, zorder=4)
        else:  # a square, widened to hold its label
            half = max(r, 0.045 * len(node.label) + 0.06)
            ax.add_patch(Rectangle((x - half, y - r), 2 * half, 2 * r, facecolor="#cfe2f3",
                                   edgecolor="black", lw=1.0, zorder=3))
            ax.text(x, y, node.label, ha="center", va="center", fontsize=7, zorder=4)
    for pth, node in nodes.items():
        x, y = pos[pth]
        kids = [pos[pth + (i,)] for i in range(len(node.children))]
        x0, x1 = min(k[0] for k in kids) - 0.42, max(k[0] for k in kids) + 0.42
        cy = kids[0][1]
        ax.add_patch(Rectangle((x0, cy - 0.5), x1 - x0, 0.5 + r + 0.12, fill=False, ls="--",
                               edgecolor="gray", lw=0.8, zorder=1))
        top = cy + r + 0.12
        ax.add_patch(FancyArrowPatch((x, y - r), (x, top), arrowstyle="-|>", mutation_scale=9,
                                     color="black", lw=0.9, zorder=2))
        if grammar is not None:
            p = grammar.prob(node.label, node.rhs)
            ax.text(x + 0.06, (y - r + top) / 2, f"{p:.2f}", ha="left", va="center", fontsize=8,
                    color="#a61c00", zorder=4)
    # The final sequence below a solid line.
    line_y = -depth - 0.95
    ax.plot([-0.6, width - 0.4], [line_y, line_y], color="black", lw=1.5)
    seq_y = line_y - 0.55
    for i, word in enumerate(leaves):
        ax.add_patch(Circle((i, seq_y), r, facecolor="#fde3c8", edgecolor="black", lw=1.0))
        ax.text(i, seq_y - r - 0.08, word, ha="center", va="top", fontsize=8)
    ax.set_xlim(-0.9, width - 0.1)
    ax.set_ylim(seq_y - 0.9, 0.6)
    ax.set_aspect("equal")
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=10)
    if path is not None:
        _save(fig, path)
        if own:
            plt.close(fig)
    return fig


def _leaf(tree: Tree, path: tuple) -> str:
    node = tree
    for i in path[:-1]:
        node = node.children[i]
    return node.children[path[-1]]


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
