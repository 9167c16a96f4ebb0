"""benchmarks/learning_speed.py: the figure's seed mean, run tags, and the sources of a run."""

from __future__ import annotations

from _scripts import benchmark_script


def _module():
    return benchmark_script("learning_speed")


def _run(points):
    return {"curve": [{"steps": s, "wall_s": w, "success": {"2": y}} for s, w, y in points]}


def test_seed_mean_carries_a_finished_run_and_sorts_the_wall_clock():
    ls = _module()
    solved_early = _run([(0, 0.0, 0.0), (100, 50.0, 1.0)])  # stopped when solved, at a fast moment
    longer = _run([(0, 0.0, 0.0), (100, 80.0, 0.5), (200, 120.0, 0.9)])
    x, y = ls._seed_mean([solved_early, longer], "2", "steps", 1.0)
    assert x == [0, 100, 200] and y == [0.0, 0.75, 0.95]
    x, y = ls._seed_mean([solved_early, longer], "2", "wall_s", 60.0)
    assert x == sorted(x) and x[-1] == 2.0
    assert y == [0.0, 0.5, 0.75, 0.95]


def test_a_runs_tag_is_everything_between_method_and_seed():
    ls = _module()
    assert ls._tag("spread-mattar-ba128-h4-g095-lr1e3-gs1-seed0", "spread", "mattar") == "ba128-h4-g095-lr1e3-gs1"
    assert ls._tag("gather-no_task_rep-gs025-seed1", "gather", "no_task_rep") == "gs025"


def test_sizes_choose_the_sources_and_only_then_enter_the_spec():
    ls = _module()
    args = ls.main.__globals__["argparse"].Namespace(
        family="gather",
        method="mattar",
        seed=0,
        steps=10,
        eval_every=5,
        eval_episodes=2,
        max_wall_s=60.0,
        threads=1,
        set=["gamma=0.95"],
        sizes=None,
    )
    assert ls._sources(args) == [f"mattar/Gather-{n}-v0" for n in (2, 4, 7, 9)]
    assert "sizes" not in ls._run_spec(args)  # checkpoints written before --sizes still resume
    args.sizes = [2, 4]
    assert ls._sources(args) == ["mattar/Gather-2-v0", "mattar/Gather-4-v0"]
    assert ls._run_spec(args)["sizes"] == [2, 4] and ls._run_spec(args)["overrides"] == {"gamma": 0.95}
