"""Which objective for mu transfers better? Zero-shot success with and without the locality term, tallied.

    python benchmarks/objective_choice.py docs/results/gather_paper results/spread_paper results/navigation_quick

Every MATTAR run of the transfer benchmark infers mu twice on the same adaptation samples (the model's own
objective, the library default ``lambda_loc=1``, and the paper's, ``lambda_loc=0``) and evaluates both z on
the same evaluation episodes (``result.json``: ``figures.eval.mattar`` and ``figures.objectives.paper.eval``).
This script reads those files from every folder given (a grid folder's ``runs/*/result.json``, or the
``*_result.json`` copies under ``docs/results/``) and prints, per family and in all, the successful
episodes under each objective on the unseen tasks, the (task, seed) pairs each objective wins, and the paired
difference in success rate with its standard error. Writes ``benchmarks/results/objective_choice.json``.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
from collections import defaultdict
from typing import Any

from _common import save_json

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "objective_choice.json")


def result_files(folder: str) -> list[str]:
    """A grid folder's finished MATTAR results, or the committed copies of them."""
    found = glob.glob(os.path.join(folder, "runs", "mattar_seed*", "result.json"))
    return sorted(found or glob.glob(os.path.join(folder, "mattar_seed*_result.json")))


def paired_rows(path: str) -> list[dict[str, Any]]:
    """One row per unseen task of one run: success under each objective, and the episodes behind them."""
    with open(path) as f:
        result = json.load(f)
    if not result.get("complete"):
        return []
    spec, figures = result["spec"], result["figures"]
    paper = (figures.get("objectives") or {}).get("paper")
    if not paper or "eval" not in paper:
        raise ValueError(f"{path}: no evaluation under the paper's objective (run before the benchmark inferred both)")
    own = figures["eval"]["mattar"]
    rows = []
    for task in spec["unseen"]:
        rows.append(
            {
                "family": spec["family"],
                "seed": spec["seed"],
                "task": task,
                "episodes": spec["eval_episodes"],
                "locality": own[task]["success_rate"],
                "paper": paper["eval"][task]["success_rate"],
                "file": path,
            }
        )
    return rows


def tally(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Successes, wins and the mean paired difference (locality - paper) with its standard error."""
    diffs = [r["locality"] - r["paper"] for r in rows]
    n = len(diffs)
    mean = sum(diffs) / n if n else float("nan")
    var = sum((d - mean) ** 2 for d in diffs) / (n - 1) if n > 1 else float("nan")
    return {
        "pairs": n,
        "episodes": sum(r["episodes"] for r in rows),
        "successes_locality": round(sum(r["locality"] * r["episodes"] for r in rows)),
        "successes_paper": round(sum(r["paper"] * r["episodes"] for r in rows)),
        "locality_wins": sum(d > 0 for d in diffs),
        "paper_wins": sum(d < 0 for d in diffs),
        "ties": sum(d == 0 for d in diffs),
        "mean_diff": mean,
        "stderr": math.sqrt(var / n) if n > 1 else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="transfer benchmark folders, or their copies under docs/results/")
    parser.add_argument("--out", default=OUT, help="where to write the JSON")
    args = parser.parse_args()
    rows: list[dict[str, Any]] = []
    for folder in args.folders:
        files = result_files(folder)
        if not files:
            raise SystemExit(f"{folder}: no finished MATTAR result.json")
        for path in files:
            rows.extend(paired_rows(path))
    by_family: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        by_family[row["family"]].append(row)
    summary = {family: tally(family_rows) for family, family_rows in sorted(by_family.items())}
    summary["all"] = tally(rows)
    print(
        "| family | (task, seed) pairs | successes, locality / paper | wins, locality / paper / ties | "
        "mean difference (locality - paper) |"
    )
    print("| --- | --- | --- | --- | --- |")
    for family, t in summary.items():
        print(
            f"| {family} | {t['pairs']} | {t['successes_locality']} / {t['successes_paper']} of {t['episodes']} | "
            f"{t['locality_wins']} / {t['paper_wins']} / {t['ties']} | {t['mean_diff']:+.3f} ± {t['stderr']:.3f} |"
        )
    save_json({"folders": args.folders, "summary": summary, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
