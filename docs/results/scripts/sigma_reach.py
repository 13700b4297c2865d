"""How long adaptive parameter noise takes to bring its measured distance to the target delta
(issue #11 item 6), per parameter-noise run of a database: the first measured distance and the
sigma it was measured at, and the first env step at which the distance came within a factor
1.5 of delta, with sigma then. Read from the training episodes' explorer_state (sigma, distance
and delta at each episode's start).

    python docs/results/scripts/sigma_reach.py DB [--tag TAG]
"""

from __future__ import annotations

import argparse
import math

from sqlalchemy import select

from storage.db import open_database
from storage.models import Episode, Run

#: "Reached": within this factor of delta, either side.
WITHIN = 1.5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("db")
    parser.add_argument("--tag")
    args = parser.parse_args()
    print("run\tenv\tagent\tdelta\tfirst distance (sigma)\treached at step (sigma)")
    with open_database(args.db, create=False, read_only=True) as db, db.session() as session:
        runs = select(Run).where(Run.explorer.in_(("param", "param-eps"))).order_by(Run.id)
        if args.tag:
            runs = runs.where(Run.tag == args.tag)
        for run in session.scalars(runs):
            rows = session.execute(
                select(Episode.global_step, Episode.explorer_state)
                .where(Episode.run_id == run.id, Episode.phase == "train")
                .order_by(Episode.index)
            ).all()
            measured = [
                (step, state["sigma"], state["distance"], state.get("delta"))
                for step, state in rows
                if state and state.get("distance") is not None
            ]
            if not measured or measured[0][3] is None:
                print(f"{run.id}\t{run.env_key}\t{run.agent}\t-\tno distance or delta stored\t-")
                continue
            delta = float(measured[0][3])
            _, sigma0, d0, _ = measured[0]
            reached = next(
                (
                    (s, sg)
                    for s, sg, d, _ in measured
                    if abs(math.log(max(d, 1e-12) / delta)) < math.log(WITHIN)
                ),
                None,
            )
            at = "never" if reached is None else f"{reached[0]} ({reached[1]:.4g})"
            print(f"{run.id}\t{run.env_key}\t{run.agent}\t{delta:.4g}\t{d0:.4g} ({sigma0:.4g})\t{at}")


if __name__ == "__main__":
    main()
