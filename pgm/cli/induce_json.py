"""The JSON object and the text output of ``pgm induce`` (split from :mod:`pgm.cli.induce`)."""

from __future__ import annotations


def result_dict(result, prior_name: str, task) -> dict:
    """The JSON shape of DESIGN.md plus extras."""
    h = result.history
    return {
        "grammar": result.grammar.to_text(),
        "pretty": result.grammar.pretty(),
        "log_posterior": result.log_posterior,
        "log_likelihood": result.log_likelihood,
        "log_prior": result.log_prior,
        "best_step": result.best_step,
        "accepted": result.accepted,
        "steps": result.steps,
        "prior": prior_name,
        "method": result.method,
        "task": task.name,
        "n_sequences": len(task.sequences),
        "n_unique_sequences": len(set(task.sequences)),
        "initial_log_posterior": result.initial.log_posterior if result.initial else None,
        "occam_window": result.occam_window,
        "map_grammar": result.map.grammar.to_text() if result.map else None,
        "map_log_posterior": result.map.log_posterior if result.map else None,
        "map_step": result.map_step,
        "history": {
            "op": [r.op for r in h],
            "accepted": [r.accepted for r in h],
            "log_posterior": [r.log_posterior for r in h],
            "log_likelihood": [r.log_likelihood for r in h],
            "log_prior": [r.log_prior for r in h],
        },
    }


def human(res: dict) -> str:
    sel = ""
    if res.get("map_log_posterior") is not None and res["log_posterior"] < res["map_log_posterior"]:
        unit = "nat" if res["occam_window"] == 1 else "nats"
        sel = (f"; the smallest within {res['occam_window']:g} {unit} of the MAP grammar's "
               f"{res['map_log_posterior']:.3f}")
    held = ""
    if res.get("held_out_n"):
        ll = res["held_out_log_likelihood"]
        held = (f"held-out: {res['held_out_produced']} of {res['held_out_n']} sequences produced, log-likelihood "
                + (f"{ll:.3f}\n" if ll is not None else "-inf (some have probability 0)\n"))
    return (f"best grammar ({res['method']}: step {res['best_step']} of {res['steps']}, {res['accepted']} accepted, "
            f"log posterior {res['log_posterior']:.3f}{sel}, prior {res['prior']}):\n{res['pretty']}{held}")
