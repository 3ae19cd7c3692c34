"""``pgm demo`` stage "ProMPs on handwriting": ProMPs fitted to LASA shapes.

For each shape: fit a ProMP to its 7 demonstrations, plot mean +- 2 std over the
demonstrations, condition on a new end point, and score a held-out demonstration forwards
and backwards (leave-one-out).  Headline figures go into the demo summary.
"""

from __future__ import annotations

import time

import torch

SHAPES = ("Angle", "GShape", "Sshape", "Khamesh")
QUICK_SHAPES = ("Angle", "GShape")
N_BASIS = 15


def fit_shapes(shapes=SHAPES, n_basis: int = N_BASIS, subsample: int = 1):
    """Fit one ProMP per LASA shape; returns ``{name: (demos, promp)}`` (demos subsampled)."""
    from ..datasets import lasa_shape
    from ..promp import ProMP

    out = {}
    for name in shapes:
        demos = [d[::subsample] for d in lasa_shape(name)]
        out[name] = (demos, ProMP.fit(demos, n_basis=n_basis))
    return out


def shape_figures(demos, promp, n_basis: int = N_BASIS) -> dict:
    """Headline numbers of one shape: coverage of the demos by mean +- 2 std, leave-one-out
    log-likelihood per sample of each held-out demo forwards vs reversed (eq. 2.5)."""
    from ..promp import ProMP

    T = demos[0].shape[0]
    mean, std = promp.mean(T), promp.std(T)
    inside = torch.stack([((d - mean).abs() <= 2 * std).all(-1) for d in demos]).double().mean()
    fwd, rev = [], []
    for i in range(len(demos)):
        rest = demos[:i] + demos[i + 1:]
        p = ProMP.fit(rest, n_basis=n_basis)
        fwd.append(float(p.log_prob(demos[i])) / T)
        rev.append(float(p.log_prob(demos[i].flip(0))) / T)
    return {
        "coverage_2std": round(float(inside), 4),
        "loo_loglik_per_sample": round(sum(fwd) / len(fwd), 3),
        "loo_loglik_per_sample_reversed": round(sum(rev) / len(rev), 3),
        "loo_forward_beats_reverse": f"{sum(f > r for f, r in zip(fwd, rev))}/{len(fwd)}",
    }


def plot_shapes(fits: dict, path, dpi: int = 110) -> None:
    """Figure: per shape, the 2-D demos with the ProMP mean, samples and a conditioned mean,
    and x(z), y(z) with the mean +- 2 std band over the demonstrations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(fits)
    fig, axes = plt.subplots(len(names), 3, figsize=(11, 2.9 * len(names)), squeeze=False)
    g = torch.Generator().manual_seed(0)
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
        via = mean[T // 2] + 1.5 * std[T // 2] * torch.tensor([1.0, -1.0], dtype=torch.float64)  # 1.5 std off
        c = p.condition(0.5, via, y_cov=1e-4)
        cm = c.mean(T)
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
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def demo_stage(ctx) -> dict:
    """Fit ProMPs to LASA handwriting shapes; figure ``promp_lasa.png``; headline figures."""
    from ..promp import project

    shapes = QUICK_SHAPES if ctx.quick else SHAPES
    subsample = 4 if ctx.quick else 1
    t0 = time.perf_counter()
    fits = fit_shapes(shapes, N_BASIS, subsample)
    fit_seconds = time.perf_counter() - t0
    per_shape = {name: shape_figures(demos, p) for name, (demos, p) in fits.items()}
    plot_shapes(fits, ctx.path("promp_lasa.png"))
    # the same shape at two durations projects to the same weights
    demos, p = fits[shapes[0]]
    d = demos[0]
    W = project([d, d[::2]], p.basis)
    dur_diff = float((W[0] - W[1]).abs().max() / W.abs().max())
    ctx.shared["lasa_promps"] = {name: p for name, (_, p) in fits.items()}
    ctx.log(f"ProMPs fitted to {len(shapes)} LASA shapes in {fit_seconds:.2f} s")
    return {
        "shapes": list(shapes),
        "n_basis": N_BASIS,
        "samples_per_demo": int(demos[0].shape[0]),
        "fit_seconds": round(fit_seconds, 3),
        "per_shape": per_shape,
        "weights_rel_diff_two_durations": round(dur_diff, 5),
    }
