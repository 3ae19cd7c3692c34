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
check asks what pybullet's getClosestPoints(left, right, margin) answers: pybullet collides each
link mesh's convex hull inflated by a 1 mm collision margin, so the question is whether two
hulls come within margin + 2 mm.  Capsules enclosing the hulls clear most configurations in one
batch (22 x 22 capsule-pair bounds, exact segment distances on the pairs the broad phase keeps);
certified hull-distance bounds (batched Frank-Wolfe on the Minkowski difference of the hull
vertices: an upper bound from a point pair, a lower bound from a separating axis) decide nearly
all flagged ones; pybullet is asked only about those within 0.5 mm of the threshold.  One
pybullet check costs a joint reset of both arms (18 resetJointState calls) plus a broad phase
and GJK over the close link pairs, a few hundred microseconds; the case reports both parts and
how many configurations each stage decided.  Collision rates are CPU time of this process.

    python benchmarks/kinematics.py --json [--quick]
"""

from __future__ import annotations

import subprocess
import sys

import torch

from _common import case, emit, median_cpu_time, median_time, parse_args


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

    # the same question as pybullet's getClosestPoints(left, right, margin): every answer is
    # compared with pybullet's on the same configurations before anything is timed; both sides
    # are timed as CPU time of this process (one thread), so a loaded machine slows both alike
    margin = collision.DEFAULT_MARGIN
    near = margin + 2 * collision.BULLET_MARGIN + collision.BAND  # pybullet inflates each hull by 1 mm
    p = scenes._bullet()
    n_ex = n_col // 4 if not args.quick else n_col
    with scenes.cleaning_scene(objects=False) as sc:
        answers = []

        def pybullet_checks():
            answers.clear()
            for i in range(n_ex):
                sc.set_q("left", ql[i])
                sc.set_q("right", qr[i])
                answers.append(bool(p.getClosestPoints(sc.arms["left"].body, sc.arms["right"].body, margin,
                                                       physicsClientId=sc.client)))

        def queries_only():  # the query alone, at the last configuration set
            for _ in range(n_ex):
                p.getClosestPoints(sc.arms["left"].body, sc.arms["right"].body, margin, physicsClientId=sc.client)

        stats = {}
        exact = collision.cell_collisions(ql[:n_ex], qr[:n_ex], margin, scene=sc, stats=stats).tolist()
        pybullet_checks()
        assert exact == answers, f"cell_collisions differs from pybullet at {[k for k, (a, b) in enumerate(zip(exact, answers)) if a != b]}"
        t_pb = median_cpu_time(pybullet_checks, repeats)
        t_query = median_cpu_time(queries_only, repeats)
        t_exact = median_cpu_time(lambda: collision.cell_collisions(ql[:n_ex], qr[:n_ex], margin, scene=sc), repeats)
    ours = (collision.arm_distance(left, ql, right, qr, upto=near) < near)[:n_ex].tolist()
    missed = sum(pb and not c for pb, c in zip(answers, ours))
    extra = sum(c and not pb for pb, c in zip(answers, ours))
    assert missed == 0, f"the capsule check missed {missed} pybullet collisions"
    t_check = median_cpu_time(lambda: collision.arm_distance(left, ql, right, qr, upto=near) < near, repeats)
    cases.append(case("collision_checks_capsules_vs_pybullet", "pybullet getClosestPoints loop", n_ex / t_pb,
                      "batched capsules, broad phase", n_col / t_check, higher_is_better=True, n=n_col,
                      pybullet_collisions=sum(answers), missed=missed, extra_capsule_positives=extra))
    cases.append(case("collision_checks_same_answers_as_pybullet", "pybullet getClosestPoints loop", n_ex / t_pb,
                      "capsules, certified hull-distance bounds, pybullet on the rest", n_ex / t_exact,
                      higher_is_better=True, n=n_ex, checked=n_ex,
                      disagreements=sum(a != b for a, b in zip(exact, answers)),
                      pybullet_us_per_check=1e6 * t_pb / n_ex, pybullet_query_us=1e6 * t_query / n_ex,
                      flagged_by_capsules=stats["flagged"], decided_contact=stats["hull_contacts"],
                      decided_free=stats["hull_free"], asked_pybullet=stats["pybullet"]))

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
                    "check costs FK + capsules + hull bounds on the flagged share + one pybullet check per "
                    "configuration left within 0.5 mm of the threshold (ceiling: 1 / that share of the "
                    "pybullet rate, before the torch part)"))


if __name__ == "__main__":
    main()
