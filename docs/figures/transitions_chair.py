"""Chair phases in a new order on the simulated Panda (thesis §3.4.2, Fig. 3.14).  Writes
``docs/img/transitions-chair.png`` and the generated ``chair`` section of ``docs/transitions.md``.

:func:`pgm.inference.pipeline.learn_library` and :func:`pgm.sim.replay.replay_chair`: ProbS learns the four phases from the six chair
demonstrations, the transition table of the demonstrations recorded back to back draws a whole
four-leg assembly (never demonstrated), every leg goes into a hole it never went into, each
phase is conditioned to start where the previous one ended (pick and insert also to end at their
leg and hole), and the Panda plays the result in pybullet.

Usage::

    python docs/figures/transitions_chair.py [--seed S] [--legs N] [--out-md PATH] [--plot PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COLORS = {"pick": "tab:blue", "show": "tab:orange", "insert": "tab:green", "return": "tab:purple"}


def plot(r, task, path, frames) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pgm.io import atomic_write_figure
    from pgm.sim.chair import _HOLES, _LEGS, _SEAT

    fig = plt.figure(figsize=(13, 8))
    ax = fig.add_subplot(2, 3, 1)
    for x in task.demos:
        ax.plot(x[:, 0], x[:, 1], color="0.75", lw=0.8)
    edges = [0, *r.boundaries.tolist(), r.wrist.shape[0] - 1]
    for k, name in enumerate(r.sequence):
        seg = r.wrist[edges[k]: edges[k + 1] + 1]
        ax.plot(seg[:, 0], seg[:, 1], color=COLORS.get(name, "k"), lw=1.6, label=name if k < 4 else None)
    for i, (lx, ly, _) in enumerate(_LEGS):
        ax.plot(lx, ly, "s", color="saddlebrown")
        ax.annotate(f"leg {i}", (lx, ly), fontsize=7, xytext=(3, 3), textcoords="offset points")
    for j, (hx, hy) in enumerate(_HOLES):
        ax.plot(_SEAT[0] + hx, _SEAT[1] + hy, "o", mfc="none", color="k")
        ax.annotate(f"hole {j}", (_SEAT[0] + hx, _SEAT[1] + hy), fontsize=7, xytext=(3, -8), textcoords="offset points")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("wrist: demonstrations (grey), new assembly")
    ax.legend(fontsize=7)
    ax.set_aspect("equal")
    ax = fig.add_subplot(2, 3, (2, 3))
    t = [i * task.dt for i in range(r.q.shape[0])]
    for d in range(7):
        ax.plot(t, r.q[:, d], lw=1, label=f"joint {d + 1}")
    for b in r.boundaries.tolist():
        ax.axvline(b * task.dt, color="0.6", ls=":", lw=0.8)
    ax.set_xlabel("time at the demonstrations' pace [s]")
    ax.set_ylabel("rad")
    ax.set_title(" ".join(r.sequence), fontsize=8)
    ax.legend(fontsize=6, ncol=7, loc="upper center")
    for k, f in enumerate(frames[:3]):
        ax = fig.add_subplot(2, 3, 4 + k)
        ax.imshow(plt.imread(f))
        ax.set_axis_off()
        ax.set_title(Path(f).stem.replace("frame_", "played step "), fontsize=8)
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=90)
    plt.close(fig)


def markdown(r, seconds: float) -> str:
    f, lib = r.figures, r.library
    pairs = ", ".join(f"leg {a} → hole {b}" for a, b in r.pairs)
    shown = ", ".join(f"leg {a} → hole {b}" for a, b in r.demonstrated)
    rows = [("learned phases K (true 4)", lib["n_primitives"]), ("boundary F1 / ARI", f"{lib['boundary_f1']:.3f} / {lib['ari']:.3f}"),
            ("ProbS sequences equal the true phases", lib["sequences_equal_truth"]),
            ("sequence drawn from the table (never demonstrated)", " ".join(r.sequence)),
            ("its log-probability under the table", f"{f['sequence_log_prob']:.3f}"),
            ("assembled pairs (none demonstrated)", pairs), ("demonstrated pairs", shown),
            ("largest wrist step at a junction / median step / largest step (cm)",
             f"{f['wrist_junction_cm']:.3f} / {f['wrist_median_step_cm']:.3f} / {f['wrist_max_step_cm']:.3f}"),
            ("largest joint step at a junction / median / largest (rad)",
             f"{f['joint_junction_step']:.4f} / {f['joint_median_step']:.4f} / {f['joint_max_step']:.4f}"),
            ("conditioned phase ends vs their leg or hole (cm)", f"{f['target_error_cm']:.2g}"),
            ("inverse kinematics: largest position (mm) / orientation (deg) error",
             f"{f['ik_position_error_mm']:.3f} / {f['ik_rotation_error_deg']:.3f}"),
            ("played slower than the demonstrations (joint speed ≤ 1.5 rad/s)", f"{f['time_scale']:.2f}x"),
            ("executed tool position at the conditioned phase ends vs target (cm)", f"{f['executed_target_error_cm']:.3f}"),
            ("largest tracking error of pybullet's position control (rad)", f"{f['max_tracking_error']:.4f}"),
            ("commanded and measured joints within the Panda's limits", f["within_joint_limits"]),
            ("arm-table contacts during the run (pybullet)", f["table_contacts"]),
            ("self-collisions at the measured configurations (link pairs apart at rest)",
             f"{f['self_contacts']} of {f['played_steps']} steps checked"),
            ("smallest arm-table distance (cm, base link excluded)", f"{f['table_clearance_cm']:.2f}"),
            ("run time (s)", f"{seconds:.1f}")]
    lines = [f"Generated by `docs/figures/transitions_chair.py` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
             f"load {os.getloadavg()[0]:.0f}).", "", "| figure | value |", "|---|---|"]
    lines += [f"| {a} | {b} |" for a, b in rows]
    lines += ["", "![chair phases in a new order on the Panda](img/transitions-chair.png)"]
    return "\n".join(lines)


def main(argv=None) -> None:
    import torch

    from pgm.inference.pipeline import learn_library
    from pgm.report import replace_section
    from pgm.sim.replay import replay_chair
    from pgm.sim.tasks import load_task

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--legs", type=int, default=4)
    ap.add_argument("--out-md", default=str(ROOT / "docs" / "transitions.md"))
    ap.add_argument("--plot", default=str(ROOT / "docs" / "img" / "transitions-chair.png"))
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    task = load_task("chair", seed=a.seed)
    with tempfile.TemporaryDirectory() as tmp:
        r = replay_chair(learn_library(task, seed=a.seed), task, a.legs, seed=a.seed, frames_every=600,
                         frame_dir=tmp, progress=lambda s: print(s, file=sys.stderr, flush=True))
        seconds = time.perf_counter() - t0
        picks = [f for f in r.frames][1::3]
        plot(r, task, a.plot, picks)
    replace_section(a.out_md, "chair", markdown(r, seconds))
    print(markdown(r, seconds))


if __name__ == "__main__":
    main()
