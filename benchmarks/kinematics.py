"""Batched kinematics against per-sample loops (same process, medians of a few repeats).

Cases: forward kinematics of all Panda links, capsule-model collision checks between the two
arms of the cleaning cell (also against pybullet's getClosestPoints), and damped least-squares
inverse kinematics to many targets at once.  Values are rates (configurations, checks or
targets per second; higher is better); ``ratio`` = batched rate / loop rate.

    python benchmarks/kinematics.py --json [--quick]
"""

from __future__ import annotations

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

    p = scenes._bullet()
    with scenes.cleaning_scene(objects=False) as sc:
        def pybullet_checks():
            for i in range(n_loop):
                sc.set_q("left", ql[i])
                sc.set_q("right", qr[i])
                p.getClosestPoints(sc.arms["left"].body, sc.arms["right"].body, collision.DEFAULT_MARGIN, physicsClientId=sc.client)

        t_pb = median_time(pybullet_checks, repeats)
    cases.append(case("collision_checks_vs_pybullet", "pybullet getClosestPoints loop", n_loop / t_pb,
                      "batched capsules", n_col / t_batch, higher_is_better=True, n=n_col))

    # inverse kinematics (position + gripper-down orientation) to field-like targets
    targets = torch.stack([torch.tensor([0.35 + 0.3 * float(torch.rand((), generator=g)),
                                         -0.3 + 0.6 * float(torch.rand((), generator=g)), 0.05], dtype=torch.float64)
                           for _ in range(n_ik)])
    down = robots.rotation_down()
    t_batch = median_time(lambda: arm.ik(targets, down), repeats)
    t_loop = median_time(lambda: [arm.ik(targets[i], down) for i in range(n_ik)], repeats)
    cases.append(case("ik_pose", "per-target loop", n_ik / t_loop, "batched", n_ik / t_batch,
                      higher_is_better=True, n=n_ik))
    emit("kinematics", "per second", cases, args, torch_threads=torch.get_num_threads())


if __name__ == "__main__":
    main()
