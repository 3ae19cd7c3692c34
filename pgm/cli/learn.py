"""``pgm learn``: reinforcement learning of grammar parameters (thesis chapter 5).

    pgm learn --task anbn|tictactoe|cleaning [--iterations N] [--samples M] [--trials K]
              [--method npg|reinforce] [--desired-length D] --seed S --json [--plot P.png]

Every learned result is reported beside its exact reference: the a^n b^n optimum of the exact
expected reward, tic-tac-toe expectimax against the same opponent (and the learned policy's
exact expected return), the minimum cleaning steps by bipartite matching on the collision map.
"""

from __future__ import annotations

import math

from . import add_output_options

TASKS = ("anbn", "tictactoe", "cleaning")
# iterations, samples, trials (cleaning: iterations per curriculum stage, samples per board)
DEFAULTS = {"anbn": (100, 500, 50), "tictactoe": (150, 100, 10), "cleaning": (25, 4, 1)}
# Rprop initial rates for NPG, constant rates for REINFORCE
NPG_RATE = {"anbn": 0.2, "tictactoe": 1.0, "cleaning": 0.5}
REINFORCE_RATE = {"anbn": 1e-2, "tictactoe": 5e-2, "cleaning": 2e-2}


def register(sub):
    p = sub.add_parser("learn", help="learn grammar parameters for a reward (natural policy gradient)")
    p.add_argument("--task", required=True, help="anbn, tictactoe or cleaning")
    p.add_argument("--iterations", type=int, default=None, help="iterations (cleaning: per curriculum stage)")
    p.add_argument("--samples", type=int, default=None, help="paths per iteration (cleaning: per board)")
    p.add_argument("--trials", type=int, default=None, help="independent trials, run as one batch")
    p.add_argument("--method", default="npg", help="npg (default) or reinforce")
    p.add_argument("--desired-length", type=float, default=10.0, help="anbn: desired sentence length d (default 10)")
    add_output_options(p, seed=True, plot=True)
    p.set_defaults(run=run, human=human)
    return p


def _method(task: str, method: str, iterations: int, samples: int, trials: int, record: bool):
    from pgm.inference.npg import NPG, Reinforce, Rprop
    from pgm.errors import ConfigError

    if method == "npg":
        if task == "tictactoe":  # trust region per state: the opening must not commit first
            return NPG(iterations=iterations, samples=samples, trials=trials, record_params=record,
                       rprop=Rprop(rate_init=NPG_RATE[task], rate_max=2.0), min_prob=1e-4, max_kl=0.3)
        return NPG(iterations=iterations, samples=samples, trials=trials, record_params=record,
                   rprop=Rprop(rate_init=NPG_RATE[task], rate_max=1.0))
    if method == "reinforce":
        return Reinforce(iterations=iterations, samples=samples, trials=trials, record_params=record,
                         learning_rate=REINFORCE_RATE[task])
    raise ConfigError(f"unknown method {method!r} (choose npg or reinforce)")


def learn(task: str, *, iterations=None, samples=None, trials=None, method="npg", seed=0,
          desired_length=10.0) -> tuple[dict, dict]:
    """Run one task; returns (JSON result, extras for plotting)."""
    from pgm.errors import ConfigError

    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r} (choose one of {', '.join(TASKS)})")
    it0, s0, k0 = DEFAULTS[task]
    iterations = it0 if iterations is None else iterations
    samples = s0 if samples is None else samples
    trials = k0 if trials is None else trials
    for name, v in (("iterations", iterations), ("samples", samples), ("trials", trials)):
        if v < 1:
            raise ConfigError(f"--{name} must be positive, got {v}")
    head = {"task": task, "method": method, "iterations": iterations, "samples": samples,
            "trials": trials, "seed": seed}
    if task == "anbn":
        return _anbn(head, desired_length)
    if task == "tictactoe":
        return _tictactoe(head)
    return _cleaning(head)


def _anbn(head, d):
    import torch

    from pgm.models.anbn import AnbnTask, expected_c, expected_length, expected_reward, optimum
    from pgm.errors import ConfigError

    if not (d > 0 and math.isfinite(d)):
        raise ConfigError(f"--desired-length must be positive, got {d}")
    task = AnbnTask(desired_length=d)
    m = _method("anbn", head["method"], head["iterations"], head["samples"], head["trials"], True)
    res = m.fit(task, seed=head["seed"])
    g = task.grammar
    mean = res.probs.mean(0)
    opt = optimum(d)
    per_trial = [expected_reward(p, d) for p in res.probs]
    hist = {k: v for k, v in res.history.items() if k != "params"}
    out = dict(head, desired_length=d, history=hist,
               parameters=[[p.lhs, " ".join(p.rhs), float(mean[i])] for i, p in enumerate(g.productions)],
               learned={"expected_reward": expected_reward(mean, d), "expected_length": expected_length(mean),
                        "expected_c": expected_c(mean),
                        "expected_reward_per_trial": per_trial},
               reference={"probs": dict(zip(["a A b", "c A b", "a A c", "a b"], opt.probs)),
                          "expected_reward": opt.expected_reward, "expected_length": opt.expected_length})
    return out, {"params": torch.tensor(res.history["params"]), "grammar": g}


def _select(history, key="return", last=10):
    """Index of the trial with the best mean training return over the last iterations."""
    rows = history[key][-last:]
    K = len(rows[0])
    means = [sum(r[k] for r in rows) / len(rows) for k in range(K)]
    return max(range(K), key=lambda k: means[k])


def _tictactoe(head):
    from pgm.models.tictactoe import TicTacToeTask
    from pgm.sim.tictactoe import evaluate_policy, expectimax, reachable_states

    task = TicTacToeTask()
    m = _method("tictactoe", head["method"], head["iterations"], head["samples"], head["trials"], False)
    res = m.fit(task, seed=head["seed"])
    evals = []
    for p in res.probs:
        e = evaluate_policy(task.policy_fn(p))
        evals.append({"expected_return": e.expected_return, "win": e.win, "draw": e.draw, "loss": e.loss})
    k = _select(res.history)
    fn = task.policy_fn(res.probs[k])
    policy = {b: [float(x) for x in fn(b)] for b in reachable_states(fn)}
    ex = expectimax()
    out = dict(head, history=res.history, selected_trial=k, policy=policy,
               evaluation=dict(evals[k], expectimax=ex.expected_return,
                               expectimax_outcome={"win": ex.win, "draw": ex.draw, "loss": ex.loss}),
               evaluations=evals)
    return out, {}


def _cleaning(head):
    import torch

    from pgm.inference.npg import curriculum
    from pgm.models.cleaning import CleaningTask, greedy_plan
    from pgm.sim.cleaning import check_plan, legal_boards, min_steps
    from pgm.sim.collision import collision_map

    cmap = collision_map()
    tasks = [CleaningTask(cmap, markers=mk, collision_penalty=5.0) for mk in range(2, 10)]
    m = _method("cleaning", head["method"], head["iterations"], head["samples"], head["trials"], False)
    stages = curriculum(m, tasks, seed=head["seed"])
    probs = stages[-1].probs
    k = 0 if probs.shape[0] == 1 else _select(stages[-1].history)
    plans = []
    n_free = n_min = raw_free = raw_min = 0
    for b in legal_boards():
        ms = min_steps(b, cmap)
        raw_steps, raw_coll = check_plan(b, greedy_plan(probs[k], b), cmap)
        raw_free += raw_coll == 0
        raw_min += raw_coll == 0 and raw_steps == ms
        steps = greedy_plan(probs[k], b, cmap)
        ns, nc = check_plan(b, steps, cmap)
        n_free += nc == 0
        n_min += nc == 0 and ns == ms
        plans.append({"board": b, "steps": [list(s) for s in steps], "min_steps": ms, "collisions": nc})
    history = {"stages": [{"markers": t.markers, **s.history} for t, s in zip(tasks, stages)]}
    out = dict(head, history=history, selected_trial=k, collision_map=cmap.tolist(), plans=plans,
               evaluation={"boards": len(plans), "collision_free": n_free, "minimum_steps": n_min,
                           "fraction_minimum": n_min / len(plans),
                           "unmasked": {"collision_free": raw_free, "minimum_steps": raw_min}})
    return out, {}


def run(args) -> dict:
    import torch

    # The learners run many small tensor ops, where intra-op threads only add synchronisation
    # (one thread is several times faster than two on a 2-core machine).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out, extra = learn(args.task, iterations=args.iterations, samples=args.samples, trials=args.trials,
                           method=args.method, seed=args.seed, desired_length=args.desired_length)
    finally:
        torch.set_num_threads(threads)
    if args.plot:
        plot(out, args.plot, extra)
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


def _band(ax, rows, label=None, color=None):
    import numpy as np

    a = np.asarray(rows, dtype=float)  # (iterations, trials)
    mu, sd = a.mean(1), a.std(1)
    x = np.arange(len(mu))
    line, = ax.plot(x, mu, label=label, color=color)
    ax.fill_between(x, mu - 2 * sd, mu + 2 * sd, alpha=0.25, color=line.get_color())


def plot(result: dict, path, extra: dict | None = None) -> None:
    """Learning curves, mean ± 2 std over trials (Figures 5.2, 5.6, 5.9), and for a^n b^n the
    parameter trajectories."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = result["task"]
    h = result["history"]
    if t == "anbn":
        fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
        _band(axes[0], h["return"])
        axes[0].set_title("average return")
        d = result["desired_length"]
        _band(axes[1], np.abs(np.asarray(h["length"]) - d))
        axes[1].set_title(f"|avg length − d|, d = {d:g}")
        _band(axes[2], h["n_c"])
        axes[2].set_title("average number of c")
        params = (extra or {}).get("params")
        if params is not None:
            g = extra["grammar"]
            for i, p in enumerate(g.productions):
                if p.lhs == "A":
                    _band(axes[3], params[:, :, i].numpy(), label=" ".join(p.rhs))
            axes[3].legend(fontsize=8)
        axes[3].set_title("parameters of A")
    elif t == "tictactoe":
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
        _band(axes[0], h["return"])
        axes[0].axhline(result["evaluation"]["expectimax"], ls="--", color="k", lw=1, label="expectimax")
        axes[0].legend(fontsize=8)
        axes[0].set_title("average return")
        for key in ("win", "draw", "loss"):
            _band(axes[1], h[key], label=key)
        axes[1].legend(fontsize=8)
        axes[1].set_title("fraction of games")
    else:
        fig, ax = plt.subplots(1, 1, figsize=(8, 3.4))
        x0 = 0
        for st in h["stages"]:
            a = np.asarray(st["return"], dtype=float)
            # mean ± 2 std over the stage's boards (and trials) per iteration
            mu = a.mean(1)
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
    fig.savefig(path, dpi=110)
    plt.close(fig)


def demo_stage(ctx) -> dict:
    """The learning stage of ``pgm demo``: a^n b^n, tic-tac-toe and (not quick) cleaning."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _demo_stage(ctx)
    finally:
        torch.set_num_threads(threads)


def _demo_stage(ctx) -> dict:
    quick = ctx.quick
    out = {}
    a, extra = learn("anbn", iterations=80 if quick else 100, samples=200 if quick else 500,
                     trials=3 if quick else 10, seed=ctx.seed)
    plot(a, ctx.path("rl-anbn.png"), extra)
    out["anbn expected length (learned / optimum)"] = [round(a["learned"]["expected_length"], 3),
                                                      round(a["reference"]["expected_length"], 3)]
    out["anbn expected reward (learned / optimum)"] = [round(a["learned"]["expected_reward"], 4),
                                                      round(a["reference"]["expected_reward"], 4)]
    t, _ = learn("tictactoe", iterations=40 if quick else 150, samples=100, trials=2 if quick else 10, seed=ctx.seed)
    plot(t, ctx.path("rl-tictactoe.png"))
    e = t["evaluation"]
    out["tictactoe exact return (learned / expectimax)"] = [round(e["expected_return"], 4), round(e["expectimax"], 4)]
    out["tictactoe win/draw/loss"] = [round(e["win"], 4), round(e["draw"], 4), round(e["loss"], 5)]
    if not quick:
        c, _ = learn("cleaning", iterations=15, samples=4, trials=1, seed=ctx.seed)
        plot(c, ctx.path("rl-cleaning.png"))
        ev = c["evaluation"]
        out["cleaning boards with collision-free minimum-step plans"] = f"{ev['minimum_steps']} / {ev['boards']}"
    ctx.shared["rl"] = out
    return out
