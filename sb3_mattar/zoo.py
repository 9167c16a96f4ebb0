"""rl-baselines3-zoo launcher for MATTAR.

``python -m rl_zoo3.train --algo mattar`` cannot work: rl-zoo fixes the ``--algo`` choices from
``rl_zoo3.utils.ALGOS`` before it imports ``--gym-packages``. This launcher registers MATTAR (and
its Optuna sampler) in rl-zoo first, then runs rl-zoo's own ``train`` / ``enjoy`` with every other
argument unchanged, so logs land in rl-zoo's layout and rl-zoo's plotting scripts read them::

    python -m sb3_mattar.zoo train --algo mattar --env mattar/Spread-4-v0 -conf zoo_configs/mattar.yml
    python -m sb3_mattar.zoo enjoy --algo mattar --env mattar/Spread-4-v0 -f logs/ --no-render
    python -m sb3_mattar.zoo optimize --algo mattar --env mattar/Spread-4-v0 -conf zoo_configs/mattar.yml \\
        --n-trials 10 --storage logs/mattar_study.log --study-name spread4
    python -m sb3_mattar.zoo adapt --model logs/mattar/mattar-Spread-4-v0_1/mattar-Spread-4-v0.zip \\
        --env mattar/Spread-5-v0 --steps 50000

``optimize`` is ``train`` with ``--optimize-hyperparameters``; ``adapt`` is ours: it loads a trained
model, infers the new task's representation, evaluates zero-shot and saves the adapted model next
to the original.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

COMMANDS = ("train", "enjoy", "optimize", "adapt")

# printed before rl-zoo's own help: what is different when --algo is mattar
TRAIN_HELP = """\
sb3_mattar.zoo train: rl-baselines3-zoo's train with MATTAR registered (--algo mattar).
Every argument below this note is rl-zoo's own; MATTAR adds:

  source tasks  --env is the first source task; the YAML key `sources` lists the others
                (zoo_configs/mattar.yml: Spread 4 + 2/7/9, Gather 4 + 2/7/9, the 8 Navigation goals).
  YAML keys     the config is keyed by the --env id; `policy: PINPolicy`, `n_timesteps`, `n_envs`
                (copies of each source) are rl-zoo's, every other key is a MATTAR constructor
                argument: sources, learning_rate, batch_size (episodes per source per update),
                buffer_size (episodes per source), target_update_interval, exploration_steps,
                task_rep_dim, phase1_kwargs (steps, updates, patience...), transfer_kwargs (lambda_h, lambda_loc...),
                task_rep ("zero": the "0 task rep." ablation), use_task_rep (false: "w/o task rep."),
                n_threads (torch threads inside MATTAR's work, default 1; rl-zoo's --num-threads
                sets torch's for the rest). -params key:value overrides any of them.
  phase 1       before the first policy step, MATTAR collects phase1_kwargs' steps random-policy
                steps per source (default 50000) and trains its representation explainer for its
                updates (default 2000; patience 3 stops once the held-out loss stops improving).
                This budget is its own: -n / n_timesteps counts the policy's steps only.
                With -params phase1_kwargs:"dict(steps=5000, updates=300)" phase 1 takes about a minute.
  after training  python -m sb3_mattar.zoo adapt --model logs/mattar/<run>/<env>.zip --env <unseen id>
                infers the unseen task's representation, evaluates zero-shot and saves the adapted model.

"""


def sample_mattar_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler for MATTAR's main hyperparameters (registered as rl-zoo's ``mattar`` sampler).

    :param trial: the Optuna trial.
    :param n_actions: unused (rl-zoo passes it for action noise).
    :param n_envs: unused.
    :param additional_args: unused.
    :return: constructor keyword arguments for :class:`sb3_mattar.MATTAR`.
    """
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 2e-3, log=True),
        "batch_size": trial.suggest_categorical("batch_size", [8, 16, 32, 64]),
        "exploration_steps": trial.suggest_categorical("exploration_steps", [5_000, 20_000, 50_000, 100_000]),
        "target_update_interval": trial.suggest_categorical("target_update_interval", [50, 100, 200, 400]),
        "task_rep_dim": trial.suggest_categorical("task_rep_dim", [8, 16, 32, 64]),
        "transfer_kwargs": {"lambda_h": trial.suggest_float("lambda_h", 1e-3, 1.0, log=True)},
    }


def convert_mattar_params(params: dict[str, Any]) -> dict[str, Any]:
    """Trial parameters are already constructor arguments (rl-zoo's converter hook)."""
    return dict(params)


def register() -> None:
    """Make rl-zoo know the ``mattar`` algorithm and its hyperparameter sampler."""
    try:
        from rl_zoo3 import hyperparams_opt, utils
    except ImportError as e:  # pragma: no cover - depends on the optional extra
        raise ImportError("the rl-zoo launcher needs the zoo extra: pip install 'sb3_mattar[zoo]'") from e

    import sb3_mattar

    utils.ALGOS["mattar"] = sb3_mattar.MATTAR
    hyperparams_opt.HYPERPARAMS_SAMPLER["mattar"] = sample_mattar_params
    hyperparams_opt.HYPERPARAMS_CONVERTER["mattar"] = convert_mattar_params


def _with_gym_package(argv: list[str]) -> list[str]:
    """rl-zoo builds envs from gymnasium ids: make sure our ids are registered in every process."""
    if "--gym-packages" in argv:
        return argv
    return [*argv, "--gym-packages", "sb3_mattar"]


def _run_zoo(script: str, argv: list[str]) -> None:
    register()
    from rl_zoo3.enjoy import enjoy
    from rl_zoo3.train import train

    entry = {"train": train, "enjoy": enjoy}[script]
    if script == "train" and ("-h" in argv or "--help" in argv):
        print(TRAIN_HELP)
    saved = sys.argv
    sys.argv = [f"sb3_mattar.zoo {script}", *_with_gym_package(argv)]
    try:
        entry()
    finally:
        sys.argv = saved


def adapt_parser() -> argparse.ArgumentParser:
    """The command line of ``sb3_mattar.zoo adapt``."""
    parser = argparse.ArgumentParser(prog="sb3_mattar.zoo adapt", description=adapt.__doc__)
    parser.add_argument("--model", required=True, help="path to a trained MATTAR .zip")
    parser.add_argument("--env", required=True, help="gymnasium id of the unseen task, e.g. mattar/Spread-5-v0")
    parser.add_argument("--steps", type=int, default=50_000, help="random-policy steps to infer the representation")
    parser.add_argument("--eval-episodes", type=int, default=32)
    parser.add_argument("--output", default=None, help="where to save the adapted model (default: beside --model)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    return parser


def adapt(argv: list[str]) -> dict[str, Any]:
    """Load a trained model, adapt it to ``--env``, evaluate zero-shot and save the adapted model."""
    args = adapt_parser().parse_args(argv)

    from sb3_mattar import MATTAR

    if not os.path.isfile(args.model):
        raise FileNotFoundError(f"no model at {args.model!r}")
    model = MATTAR.load(args.model, device=args.device)
    rep = model.adapt(args.env, steps=args.steps, seed=args.seed)
    result = model.evaluate(args.env, n_episodes=args.eval_episodes)
    env_name = args.env.replace("/", "-")
    output = args.output or os.path.join(os.path.dirname(os.path.abspath(args.model)), f"adapted_{env_name}.zip")
    model.save(output)
    summary = {"env": args.env, "weights": rep.weights, "zero_shot": result, "saved_to": output}
    print("Task weights (mu):")
    for source, weight in rep.top(len(rep.weights)):
        print(f"  {source:<32s} {weight:.3f}")
    print(f"Zero-shot on {args.env}: {json.dumps(result)}")
    print(f"Adapted model saved to {output}")
    with open(os.path.splitext(output)[0] + ".json", "w") as f:
        json.dump(summary, f, indent=2, default=float)
    return summary


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(__doc__)
        print(f"usage: python -m sb3_mattar.zoo {{{','.join(COMMANDS)}}} [rl-zoo arguments]")
        sys.exit(0 if argv and argv[0] in ("-h", "--help") else 2)
    command, rest = argv[0], argv[1:]
    if command == "adapt":
        adapt(rest)
    elif command == "optimize":
        _run_zoo("train", [*rest, "--optimize-hyperparameters"] if "-optimize" not in rest else rest)
    else:
        _run_zoo(command, rest)


if __name__ == "__main__":
    main()
