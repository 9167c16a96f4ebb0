"""Train MATTAR on several Spread team sizes at once, evaluate, save and reload.

    python examples/train_spread.py --steps 200000
    python examples/train_spread.py --sources mattar/Spread-2-v0 --steps 12000 --fast   # ~2 minutes on a laptop CPU

One set of weights serves every team size: the evaluation includes a size that was not trained
on, fed with z = 0 here (transfer with a learned z is ``model.adapt``, phase 1 of the paper).
"""

from __future__ import annotations

import argparse

import numpy as np

from sb3_mattar import MATTAR


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sources", nargs="+", default=["mattar/Spread-2-v0", "mattar/Spread-3-v0", "mattar/Spread-4-v0"])
    parser.add_argument("--unseen", default="mattar/Spread-5-v0")
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--fast", action="store_true", help="short-run settings (lr 1e-3, quick epsilon decay)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", default="spread_mattar.zip")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of MATTAR's work (its n_threads)")
    args = parser.parse_args()

    kwargs = {}
    if args.fast:
        kwargs = {
            "batch_size": 16,
            "learning_rate": 1e-3,
            "exploration_steps": 8000,
            "target_update_interval": 100,
        }
    model = MATTAR("PINPolicy", args.sources, n_envs=8, verbose=1, seed=args.seed, n_threads=args.threads, **kwargs)
    model.learn(total_timesteps=args.steps, log_interval=20)

    for task_id in args.sources:
        print(task_id, model.evaluate(task_id, n_episodes=32, seed=1))
    # an unseen team size through the same weights, with a neutral z
    print(args.unseen, "(z = 0)", model.evaluate(args.unseen, n_episodes=32, z=np.zeros(model.task_rep_dim), seed=1))

    model.save(args.save)
    loaded = MATTAR.load(args.save)
    print("reloaded:", loaded.task_ids, loaded.evaluate(args.sources[0], n_episodes=32, seed=1))


if __name__ == "__main__":
    main()
