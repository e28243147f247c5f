"""``mcem-jax ask`` and ``tell``: a learning session whose rollouts are flown outside JAX
(:mod:`mcem_jax.experiments.session`)."""

from __future__ import annotations

from pathlib import Path


def cmd_ask(args) -> int:
    from mcem_jax.experiments.session import locked, open_session

    with locked(args.session):
        session = open_session(args.session, args.config, args.set or [])
        plan = session.ask()
    if hasattr(plan, "points"):
        what = (f"line search: {plan.points.shape[0]} points, {int(plan.rollouts)} rollouts of "
                f"{int(plan.steps)} steps each")
    else:
        what = f"{plan.eps.shape[0]} rollouts of at most {int(plan.steps)} steps"
    print(f"iteration {int(plan.iteration)}: {what}; wrote {Path(args.session) / 'plan.json'}")
    return 0


def cmd_tell(args) -> int:
    from mcem_jax.experiments.results import read_results
    from mcem_jax.experiments.session import locked, open_session

    results = read_results(args.results)
    with locked(args.session):                 # a second tell waits, then finds it told
        session = open_session(args.session)
        row = session.tell(results)
    if row.get("line_search") == "pending":
        print(f"iteration {row['iteration']}: rollouts told (explore_return "
              f"{row['explore_return']:.4g}); the line search's points are next (ask)")
        return 0
    print(f"iteration {row['iteration']} told: explore_return {row['explore_return']:.4g}, "
          f"theta {row['theta']}; saved {Path(args.session) / 'state.npz'}")
    return 0

