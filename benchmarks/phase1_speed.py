"""Phase 1 at the library's defaults, end to end through ``learn()``, and the mu it leads to.

Phase 1 on Spread 2/4/7/9: 50k random-policy steps per source (plus the held-out steps), then
700 explainer updates (the default) of 256 transitions per source (``--patience 3``: stop early once the held-out
loss has not improved by 1% in three evaluations 100 updates apart). Target: <= 5 minutes on a 2-core
CPU. Then ``adapt("mattar/Spread-5-v0", steps=50_000)`` (target: <= 60 s) and its mu.

    python benchmarks/phase1_speed.py                      # the defaults (no early stop)
    python benchmarks/phase1_speed.py --patience 3         # early stop
    python benchmarks/phase1_speed.py --quick              # small budgets, a smoke run

Writes ``benchmarks/results/phase1_speed.json`` (with the load average while it ran: the machine is
shared, so compare runs made at the same time, not across days).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

from _common import save_json  # noqa: E402  (the benchmarks folder)

from sb3_mattar import MATTAR
from sb3_mattar.mattar.hyperparameters import Phase1Config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sources", nargs="+", type=int, default=[2, 4, 7, 9], help="Spread team sizes")
    parser.add_argument("--unseen", nargs="+", type=int, default=[5], help="Spread sizes to adapt to (the first is timed)")
    parser.add_argument("--repr-steps", type=int, default=50_000)
    parser.add_argument("--repr-updates", type=int, default=Phase1Config.updates, help="explainer updates")
    parser.add_argument("--patience", type=int, default=0, help="phase1_kwargs['patience']; 0: no early stop (the default)")
    parser.add_argument("--adapt-steps", type=int, default=50_000)
    parser.add_argument("--threads", type=int, default=1, help="MATTAR's n_threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--progress", action="store_true", help="progress bars")
    parser.add_argument("--quick", action="store_true", help="small budgets (smoke run)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "phase1_speed.json"))
    args = parser.parse_args()
    if args.quick:
        args.repr_steps, args.repr_updates, args.adapt_steps = 2_000, 60, 2_000
    sources = [f"mattar/Spread-{n}-v0" for n in args.sources]
    model = MATTAR(
        "PINPolicy",
        sources,
        phase1_kwargs={"steps": args.repr_steps, "updates": args.repr_updates, "patience": args.patience or None},
        n_threads=args.threads,
        seed=args.seed,
        verbose=1,
    )
    load_before = os.getloadavg()
    start = time.perf_counter()
    model.learn(0, progress_bar=args.progress)  # phase 1 only: no policy step
    phase1_s = time.perf_counter() - start
    history = model.repr_history
    print(
        f"phase 1: {phase1_s:.0f} s ({history['collect_seconds']:.0f} s collecting, {history['train_seconds']:.0f} s for "
        f"{history['updates']} explainer updates{', stopped early' if history['stopped_early'] else ''}; target <= 300 s)"
    )
    adapted = {}
    for n in args.unseen:
        task = f"mattar/Spread-{n}-v0"
        start = time.perf_counter()
        rep = model.adapt(task, steps=args.adapt_steps, seed=args.seed + 100 + n)
        adapted[task] = {"seconds": time.perf_counter() - start, "weights": rep.weights, "source_errors": rep.source_errors}
        print(f"adapt {task} ({args.adapt_steps} steps): {adapted[task]['seconds']:.0f} s (target <= 60 s), mu {rep.top(2)}")
    save_json(
        {
            "machine": f"{platform.machine()}, {os.cpu_count()} cores (shared with other jobs while measured)",
            "load_average_before": load_before,
            "load_average_after": os.getloadavg(),
            "args": vars(args),
            "phase1_seconds": phase1_s,
            "repr_history": history,
            "adapt": adapted,
        },
        args.out,
    )


if __name__ == "__main__":
    main()
