"""How far apart two explorers' runs must be before a P(X > Y) claim is decided, at k seeds each
on one task: every way k runs of X can fall among k runs of Y (their rank interleavings; ties
left out), with the interval ``pnoise claims`` computes (pnoise_cli.report.stats, a stratified
bootstrap), read as "X beats Y" (holds when the 95 % CI is above 0.5, fails when it is at or
below 0.5, else undecided).

    python docs/results/scripts/decidable.py [--seeds 3,4,5,6]

Prints per k: the interleavings, how many of them hold, fail or stay undecided, the smallest
P(X > Y) that holds and the largest that fails. A claim whose P lies between those two stays
undecided at k seeds whatever the scale: only more seeds can decide it.
"""

from __future__ import annotations

import argparse
from itertools import combinations

from pnoise_cli.report.stats import probability_of_improvement_interval


def verdict(low: float, high: float) -> str:
    if low > 0.5:
        return "holds"
    if high <= 0.5:
        return "fails"
    return "undecided"


def interleavings(k: int) -> list[tuple[list[float], list[float]]]:
    """Every placement of k runs of X among 2k ranks, the other k ranks Y's."""
    out = []
    for ranks in combinations(range(2 * k), k):
        x = [float(r) for r in ranks]
        y = [float(r) for r in range(2 * k) if r not in ranks]
        out.append((x, y))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="3,4,5,6", help="comma-separated seed counts k")
    args = parser.parse_args()
    print("seeds\tinterleavings\tholds\tfails\tundecided\tsmallest P that holds\tlargest P that fails")
    for k in (int(s) for s in args.seeds.split(",")):
        counts = {"holds": 0, "fails": 0, "undecided": 0}
        hold_p: list[float] = []
        fail_p: list[float] = []
        for x, y in interleavings(k):
            interval = probability_of_improvement_interval([x], [y])
            assert interval is not None
            v = verdict(interval.low, interval.high)
            counts[v] += 1
            if v == "holds":
                hold_p.append(interval.estimate)
            elif v == "fails":
                fail_p.append(interval.estimate)
        smallest = f"{min(hold_p):.3f}" if hold_p else "-"
        largest = f"{max(fail_p):.3f}" if fail_p else "-"
        total = sum(counts.values())
        print(
            f"{k}\t{total}\t{counts['holds']}\t{counts['fails']}\t{counts['undecided']}\t{smallest}\t{largest}"
        )


if __name__ == "__main__":
    main()
