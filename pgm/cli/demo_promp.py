"""``pgm demo`` stage "ProMPs on handwriting": ProMPs fitted to LASA shapes.

For each shape: fit a ProMP to its 7 demonstrations, plot mean +- 2 std over the
demonstrations, condition on a new end point, and score a held-out demonstration forwards
and backwards (leave-one-out: :func:`pgm.metrics.promp_scores`; the figure:
:func:`pgm.plots.plot_promp_shapes`).  Headline figures go into the demo summary.
"""

from __future__ import annotations

SHAPES = ("Angle", "GShape", "Sshape", "Khamesh")
QUICK_SHAPES = ("Angle",)
N_BASIS = 15


def demo_stage(ctx) -> dict:
    """Fit ProMPs to LASA handwriting shapes; figure ``promp_lasa.png``; headline figures."""
    import time

    from ..datasets import lasa_shape
    from ..metrics import promp_scores
    from ..plots import plot_promp_shapes
    from ..promp import ProMP, project

    shapes = QUICK_SHAPES if ctx.quick else SHAPES
    subsample = 4 if ctx.quick else 1
    t0 = time.perf_counter()
    fits = {}
    for name in shapes:
        demos = [d[::subsample] for d in lasa_shape(name)]
        fits[name] = (demos, ProMP.fit(demos, n_basis=N_BASIS))
    fit_seconds = time.perf_counter() - t0
    per_shape = {name: promp_scores(demos, p, N_BASIS) for name, (demos, p) in fits.items()}
    plot_promp_shapes(fits, ctx.path("promp_lasa.png"))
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
