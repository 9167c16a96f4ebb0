"""Phase 1 inside learn(): its budget, early stop, logs under repr/, progress, and the library's torch threads."""

from __future__ import annotations

import glob
import os

import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

from sb3_mattar import MATTAR
from sb3_mattar.common.utils import torch_threads
from sb3_mattar.mattar import phase1

SOURCES = ["mattar/Spread-2-v0", "mattar/Spread-3-v0"]
SMALL = {"n_envs": 2, "batch_size": 4, "buffer_size": 40, "phase1_kwargs": {"steps": 300, "updates": 12}, "seed": 0}


@pytest.fixture
def eval_every_5(monkeypatch):
    # phase 1 measures its held-out loss every 100 updates; every 5 keeps these tests short
    monkeypatch.setattr(phase1, "EVAL_INTERVAL", 5)


class ThreadsSeen(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.seen: set[int] = set()

    def _on_step(self) -> bool:
        self.seen.add(th.get_num_threads())
        return True


@pytest.fixture
def two_threads():
    # the user's own setting, which the library must give back
    with torch_threads(2):
        yield


def test_library_work_uses_n_threads_and_restores_the_callers(two_threads, monkeypatch):
    model = MATTAR("PINPolicy", SOURCES, **{**SMALL, "phase1_kwargs": {"steps": 300, "updates": 2}})
    callback = ThreadsSeen()
    model.learn(100, callback=callback)
    assert callback.seen == {1} and th.get_num_threads() == 2
    seen = []
    original = model._run_episodes
    monkeypatch.setattr(model, "_run_episodes", lambda *args: seen.append(th.get_num_threads()) or original(*args))
    model.evaluate(SOURCES[0], n_episodes=2)
    assert seen == [1] and th.get_num_threads() == 2
    model.adapt("mattar/Spread-4-v0", steps=100, n_updates=2)
    assert th.get_num_threads() == 2
    # None leaves torch's setting alone
    untouched = MATTAR("PINPolicy", SOURCES[0], n_threads=None, use_task_rep=False, **SMALL)
    callback = ThreadsSeen()
    untouched.learn(20, callback=callback)
    assert callback.seen == {2}


def test_threads_restored_after_an_error(two_threads):
    model = MATTAR("PINPolicy", SOURCES, **SMALL)
    with pytest.raises(ValueError, match="explainer is not trained yet"):
        model.adapt("mattar/Spread-4-v0", steps=10)
    assert th.get_num_threads() == 2


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_n_threads_must_be_none_or_a_positive_int(bad):
    with pytest.raises(ValueError, match="n_threads must be None .* or an int >= 1"):
        MATTAR("PINPolicy", SOURCES, n_threads=bad, **SMALL)


def test_phase_one_logs_under_repr_in_the_same_run_as_phase_two(tmp_path):
    model = MATTAR("PINPolicy", SOURCES, tensorboard_log=str(tmp_path), **SMALL)
    model.learn(200, log_interval=1)
    runs = sorted(os.listdir(tmp_path))
    assert runs == ["MATTAR_1"], f"phase 1 and phase 2 must share one TensorBoard run, got {runs}"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(glob.glob(str(tmp_path / "MATTAR_1" / "events.*"))[0])
    events.Reload()
    tags = set(events.Tags()["scalars"])
    expected = {"repr/loss", "repr/val_loss", f"repr/loss_{SOURCES[0]}", f"repr/val_loss_{SOURCES[1]}", "time/fps"}
    assert expected <= tags, sorted(tags)


def test_phase_one_logs_to_a_custom_logger_and_records_its_history(tmp_path, eval_every_5):
    model = MATTAR("PINPolicy", SOURCES, **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(100)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"repr/loss", "repr/val_loss", "repr/updates"} <= set(header)
    history = model.repr_history
    assert history["updates"] == 12 and not history["stopped_early"]
    assert [update for update, _ in history["validation"]] == [5, 10, 12]
    assert set(history["validation"][0][1]) == set(SOURCES)
    model.save(tmp_path / "model")
    assert MATTAR.load(tmp_path / "model").repr_history == history


def test_phase_one_stops_early_once_the_validation_loss_converges(capsys, eval_every_5):
    # a held-out loss that does not fall by 1% within 5 updates (patience 1) stops phase 1 long before 2000
    model = MATTAR(
        "PINPolicy", SOURCES, verbose=1, **{**SMALL, "phase1_kwargs": {"steps": 300, "updates": 2000, "patience": 1}}
    )
    model.learn(50)
    out = capsys.readouterr().out
    assert model.repr_history["updates"] < 2000 and model.repr_history["stopped_early"]
    assert "validation loss converged" in out and f"stopped after {model.repr_history['updates']} of 2000 updates" in out
    with pytest.raises(ValueError, match="phase1_kwargs\\['patience'\\] must be an int >= 1 \\(or None"):
        MATTAR("PINPolicy", SOURCES, phase1_kwargs={"patience": 0})


def test_verbose_says_phase_one_has_its_own_budget_and_how_long_it_takes(capsys):
    model = MATTAR("PINPolicy", SOURCES, verbose=1, **{**SMALL, "phase1_kwargs": {"steps": 300, "updates": 30}})
    model.learn(64, progress_bar=True)
    out = capsys.readouterr().out
    assert "2 source tasks x 300 random-policy steps" in out
    assert "total_timesteps=64 counts phase 2 only" in out
    assert "s per explainer update: at most" in out and "more for 20 updates" in out
    assert "Phase 1: 30 explainer updates in" in out
