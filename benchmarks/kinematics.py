"""Batched kinematics against per-sample loops (same process, medians of a few repeats).

Cases: forward kinematics of all Panda links (also with a competing CPU-bound process running
beside it, to show that the chosen thread setting holds up under contention), capsule-model
collision checks between the two arms of the cleaning cell (also against pybullet's
getClosestPoints asking the same question: closer than the margin?), and damped least-squares
inverse kinematics to many targets at once.  Values are rates (configurations, checks or
targets per second; higher is better); ``ratio`` = batched rate / loop rate.

Ceilings: batched FK is memory-bound — 13 frames x a few (B, 3, 3) operations, so its rate is
bounded by streaming ~1 kB per configuration through one core (millions per second); the loop
pays torch's per-operation dispatch (microseconds) ~150 times per configuration.  A collision
check is bounded by its 22 x 22 capsule-pair bounds plus the exact segment distances of the
pairs the broad phase keeps; pybullet's check is bounded by its per-call overhead and its
convex-mesh GJK per link pair.

    python benchmarks/kinematics.py --json [--quick]
"""

from __future__ import annotations

import subprocess
import sys

import torch

from _common import case, emit, median_time, parse_args


def main():
    args = parse_args(__doc__.splitlines()[0])
    from pgm.sim import collision, robots, scenes

    n_fk, n_loop, n_col, n_ik = (200, 20, 200, 8) if args.quick else (4096, 200, 4096, 64)
    repeats = 1 if args.quick else 3
    arm = robots.panda()
    g = torch.Generator().manual_seed(0)
    q = arm.lower + (arm.upper - arm.lower) * torch.rand(n_fk, arm.n_dof, generator=g, dtype=torch.float64)
    cases = []

    # forward kinematics of all 13 links
    t_batch = median_time(lambda: arm.link_poses(q), repeats)
    t_loop = median_time(lambda: [arm.link_poses(q[i]) for i in range(n_loop)], repeats)
    cases.append(case("fk_all_links", "per-sample loop", n_loop / t_loop, "batched", n_fk / t_batch,
                      higher_is_better=True, n=n_fk))
    # the same with a CPU-bound job beside it (both sides measured while it runs)
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        t_batch_busy = median_time(lambda: arm.link_poses(q), repeats)
        t_loop_busy = median_time(lambda: [arm.link_poses(q[i]) for i in range(n_loop)], repeats)
    finally:
        spinner.kill()
        spinner.wait()
    cases.append(case("fk_all_links_with_another_job", "per-sample loop", n_loop / t_loop_busy, "batched",
                      n_fk / t_batch_busy, higher_is_better=True, n=n_fk))

    # capsule collision checks between the two cleaning arms
    cell = scenes.cleaning_robots()
    left, right = cell["left"], cell["right"]
    paths_l, paths_r = collision._cell_paths(8)
    ql = paths_l.reshape(-1, 9)[torch.randint(0, 72, (n_col,), generator=g)]
    qr = paths_r.reshape(-1, 9)[torch.randint(0, 72, (n_col,), generator=g)]
    t_batch = median_time(lambda: collision.arm_distance(left, ql, right, qr), repeats)
    t_loop = median_time(lambda: [collision.arm_distance(left, ql[i], right, qr[i]) for i in range(n_loop)], repeats)
    cases.append(case("capsule_collision_checks", "per-sample loop", n_loop / t_loop, "batched", n_col / t_batch,
                      higher_is_better=True, n=n_col))

    margin = collision.DEFAULT_MARGIN
    p = scenes._bullet()
    with scenes.cleaning_scene(objects=False) as sc:
        answers = []

        def pybullet_checks():
            answers.clear()
            for i in range(n_loop):
                sc.set_q("left", ql[i])
                sc.set_q("right", qr[i])
                answers.append(bool(p.getClosestPoints(sc.arms["left"].body, sc.arms["right"].body, margin,
                                                       physicsClientId=sc.client)))

        t_pb = median_time(pybullet_checks, repeats)
        n_ex = n_loop * 4
        t_exact = median_time(lambda: collision.cell_collisions(ql[:n_ex], qr[:n_ex], margin, scene=sc), repeats)
        exact = collision.cell_collisions(ql[:n_loop], qr[:n_loop], margin, scene=sc).tolist()
    t_check = median_time(lambda: collision.arm_distance(left, ql, right, qr, upto=margin) < margin, repeats)
    ours = (collision.arm_distance(left, ql, right, qr, upto=margin) < margin)[:n_loop].tolist()
    missed = sum(pb and not c for pb, c in zip(answers, ours))
    extra = sum(c and not pb for pb, c in zip(answers, ours))
    assert missed == 0, f"the capsule check missed {missed} pybullet collisions"
    assert exact == answers, f"cell_collisions differs from pybullet at {[k for k, (a, b) in enumerate(zip(exact, answers)) if a != b]}"
    cases.append(case("collision_checks_capsules_vs_pybullet", "pybullet getClosestPoints loop", n_loop / t_pb,
                      "batched capsules, broad phase", n_col / t_check, higher_is_better=True, n=n_col,
                      pybullet_collisions=sum(answers), missed=missed, extra_capsule_positives=extra))
    cases.append(case("collision_checks_same_answers_as_pybullet", "pybullet getClosestPoints loop", n_loop / t_pb,
                      "capsules, hull-point certificates, pybullet on the rest", n_ex / t_exact, higher_is_better=True, n=n_ex,
                      checked=n_loop, disagreements=sum(a != b for a, b in zip(exact, answers))))

    # inverse kinematics (position + gripper-down orientation) to field-like targets
    targets = torch.stack([torch.tensor([0.35 + 0.3 * float(torch.rand((), generator=g)),
                                         -0.3 + 0.6 * float(torch.rand((), generator=g)), 0.05], dtype=torch.float64)
                           for _ in range(n_ik)])
    down = robots.rotation_down()
    t_batch = median_time(lambda: arm.ik(targets, down), repeats)
    t_loop = median_time(lambda: [arm.ik(targets[i], down) for i in range(n_ik)], repeats)
    cases.append(case("ik_pose", "per-target loop", n_ik / t_loop, "batched", n_ik / t_batch,
                      higher_is_better=True, n=n_ik))
    emit("kinematics", "per second", cases, args, torch_threads=torch.get_num_threads(),
         kinematics_threads=robots.THREADS,
         reasoning=("batched FK streams a few (B, 3, 3) arrays per frame through one core (memory-bound), the "
                    "loop pays torch's per-operation dispatch ~150 times per configuration; the exact collision "
                    "check is bounded by pybullet's cost on the flagged configurations that hull-point "
                    "certificates do not decide (ceiling: 1 / that share of the pybullet rate)"))


if __name__ == "__main__":
    main()
