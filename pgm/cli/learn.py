"""``pgm learn``: reinforcement learning of grammar parameters (thesis chapter 5).

    pgm learn --task anbn|tictactoe|cleaning [--iterations N] [--samples M] [--trials K]
              [--method npg|reinforce] [--desired-length D] --seed S --json [--plot P.png]

Every learned result is reported beside its exact reference: the a^n b^n optimum of the exact
expected reward, tic-tac-toe expectimax against the same opponent (and the learned policy's
exact expected return), the minimum cleaning steps by bipartite matching on the collision map.
The tasks and their learner settings are the registry's (:mod:`pgm.sim.tasks`, kind ``rl``); the
work is :func:`pgm.inference.tasks.learn`, the figure :func:`pgm.plots.plot_learning`.
"""

from __future__ import annotations

from . import add_output_options, add_task_argument

LEARN_METHODS = ("npg", "reinforce")  # the learners of pgm.inference.tasks.learner


def register(sub):
    p = sub.add_parser("learn", help="learn grammar parameters for a reward (natural policy gradient)")
    add_task_argument(p, "rl", required=True, help="reward task")
    p.add_argument("--iterations", type=int, default=None, help="iterations (cleaning: per curriculum stage)")
    p.add_argument("--samples", type=int, default=None, help="paths per iteration (cleaning: per board)")
    p.add_argument("--trials", type=int, default=None, help="independent trials, run as one batch")
    p.add_argument("--method", default="npg", choices=LEARN_METHODS, help="npg (default) or reinforce")
    p.add_argument("--desired-length", type=float, default=10.0, help="anbn: desired sentence length d (default 10)")
    p.add_argument("--out-policy", metavar="P.json", default=None,
                   help="tictactoe/cleaning: write the learned policy for pgm sim play")
    add_output_options(p, seed=True, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def learn_task(name: str, *, iterations=None, samples=None, trials=None, method="npg", seed=0,
               desired_length=10.0) -> tuple[dict, dict]:
    """Resolve the registry's task ``name`` and run :func:`pgm.inference.tasks.learn` on it."""
    from pgm.errors import ConfigError
    from pgm.inference.tasks import learn
    from pgm.sim.tasks import get

    spec = get(name, "rl")
    for opt, v in (("iterations", iterations), ("samples", samples), ("trials", trials)):
        if v is not None and v < 1:
            raise ConfigError(f"--{opt} must be positive, got {v}")
    from pgm.budget import check

    check((samples or 0) * 4096, f"learning with {samples} samples per iteration", "lower --samples")  # ~4 kB per path
    task = spec.load(seed=seed, **({"desired_length": desired_length} if name == "anbn" else {}))
    return learn(task, iterations=iterations, samples=samples, trials=trials, method=method, seed=seed)


def run(args) -> dict:
    from ..plots import plot_learning

    if args.out_policy and args.task not in ("tictactoe", "cleaning"):
        from pgm.errors import ConfigError

        raise ConfigError(f"--out-policy is written for tictactoe and cleaning, not {args.task!r}")
    out, extra = learn_task(args.task, iterations=args.iterations, samples=args.samples, trials=args.trials,
                            method=args.method, seed=args.seed, desired_length=args.desired_length)
    if args.out_policy:
        from pgm.io import save_policy

        save_policy(args.out_policy, out)
        out["files"] = {"policy": args.out_policy}
    if args.plot:
        plot_learning(out, args.plot, extra)
    return out


def human(result: dict) -> str:
    t = result["task"]
    lines = [f"{t}: {result['method']}, {result['iterations']} iterations x {result['samples']} samples x {result['trials']} trials"]
    if t == "anbn":
        L, R = result["learned"], result["reference"]
        lines.append(f"  learned: E r = {L['expected_reward']:.4f}, E|T| = {L['expected_length']:.3f}, E|T|_c = {L['expected_c']:.4f}")
        lines.append(f"  optimum: E r = {R['expected_reward']:.4f}, E|T| = {R['expected_length']:.3f}")
        for lhs, rhs, p in result["parameters"]:
            lines.append(f"  {lhs} -> {rhs} [{p:.4f}]")
    elif t == "tictactoe":
        e = result["evaluation"]
        lines.append(f"  exact expected return {e['expected_return']:.4f} (expectimax {e['expectimax']:.4f}); "
                     f"win {e['win']:.4f}, draw {e['draw']:.4f}, loss {e['loss']:.5f}")
    else:
        e = result["evaluation"]
        lines.append(f"  {e['boards']} boards: {e['collision_free']} collision-free plans, {e['minimum_steps']} with the minimum number of steps")
    return "\n".join(lines)


def demo_stage(ctx) -> dict:
    """The learning stage of ``pgm demo``: a^n b^n, tic-tac-toe and (not quick) cleaning."""
    from ..plots import plot_learning

    quick = ctx.quick
    out = {}
    a, extra = learn_task("anbn", iterations=80 if quick else 100, samples=200 if quick else 500,
                          trials=3 if quick else 10, seed=ctx.seed)
    plot_learning(a, ctx.path("rl-anbn.png"), extra)
    out["anbn expected length (learned / optimum)"] = [round(a["learned"]["expected_length"], 3),
                                                      round(a["reference"]["expected_length"], 3)]
    out["anbn expected reward (learned / optimum)"] = [round(a["learned"]["expected_reward"], 4),
                                                      round(a["reference"]["expected_reward"], 4)]
    t, _ = learn_task("tictactoe", iterations=40 if quick else 150, samples=100, trials=2 if quick else 10,
                      seed=ctx.seed)
    plot_learning(t, ctx.path("rl-tictactoe.png"))
    e = t["evaluation"]
    out["tictactoe exact return (learned / expectimax)"] = [round(e["expected_return"], 4), round(e["expectimax"], 4)]
    out["tictactoe win/draw/loss"] = [round(e["win"], 4), round(e["draw"], 4), round(e["loss"], 5)]
    if not quick:
        c, _ = learn_task("cleaning", iterations=15, samples=4, trials=1, seed=ctx.seed)
        plot_learning(c, ctx.path("rl-cleaning.png"))
        ev = c["evaluation"]
        out["cleaning boards with collision-free minimum-step plans"] = f"{ev['minimum_steps']} / {ev['boards']}"
    ctx.shared["rl"] = out
    return out
