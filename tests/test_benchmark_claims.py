"""Several processes on one benchmark folder: each run is done once, and a dead holder blocks nothing.

The runs are fake (``test_benchmark``'s deterministic figures) and slowed down, so that the
processes overlap; the grids are real ``transfer_benchmark`` calls in real processes.
"""

from __future__ import annotations

import multiprocessing
import os
import time

from test_benchmark import fake_finetune_run, fake_transfer_run, n_calls, tiny_config

from sb3_mattar.benchmark import RunSpec, runner, transfer_benchmark
from sb3_mattar.benchmark.claims import RunClaim, claim_holder
from sb3_mattar.benchmark.status import format_status, grid_status
from sb3_mattar.benchmark.suite import finetune_benchmark

PIDS = "pids.log"
ENDED = "holder_ended"


def slow_fake_run(spec: RunSpec, folder: str) -> dict:
    """``fake_transfer_run`` after a second, noting which process ran it and when it started."""
    with open(os.path.join(folder, PIDS), "a") as f:
        f.write(f"{os.getpid()} {time.time()}\n")
    time.sleep(1.0)
    return fake_transfer_run(spec, folder)


def noted_finetune_run(spec: RunSpec, folder: str) -> dict:
    """``fake_finetune_run``, noting which process ran it and when it started."""
    with open(os.path.join(folder, PIDS), "a") as f:
        f.write(f"{os.getpid()} {time.time()}\n")
    return fake_finetune_run(spec, folder)


def share_grid(out: str, config: dict) -> None:
    """One of the processes given the same command: the whole grid, polling the held runs often."""
    runner.HELD_POLL_S = 0.2
    transfer_benchmark(out, config, run_fn=slow_fake_run, progress=False)


def hold_claim(folder: str, seconds: float, taken, until: str | None = None) -> None:
    """Hold a run's claim for ``seconds`` (or, with ``until``, until that file exists: at most ``seconds``), then end
    without a result (a run killed mid-training)."""
    claim = RunClaim(folder)
    assert claim.acquire()
    taken.set()
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not (until is not None and os.path.exists(until)):
        time.sleep(0.05 if until is not None else max(0.0, deadline - time.monotonic()))
    with open(os.path.join(folder, ENDED), "w") as f:
        f.write(str(time.time()))
    os._exit(0)  # no release: the kernel drops the lock when the process ends


def starts(out: str) -> dict[str, list[tuple[int, float]]]:
    """Run name -> (process id, start time) of every time it ran."""
    found = {}
    for name in sorted(os.listdir(os.path.join(out, "runs"))):
        with open(os.path.join(out, "runs", name, PIDS)) as f:
            found[name] = [(int(pid), float(when)) for pid, when in (line.split() for line in f)]
    return found


def test_a_claim_is_exclusive_until_released(tmp_path):
    first, second = RunClaim(str(tmp_path / "run")), RunClaim(str(tmp_path / "run"))
    assert first.acquire() and first.acquire()  # holding it already is holding it
    assert not second.acquire()
    assert first.holder()["pid"] == os.getpid()
    first.release()
    assert second.acquire()
    second.release()


def test_status_names_the_process_that_holds_a_run_and_nobody_once_it_ended(tmp_path):
    out = str(tmp_path / "grid")
    transfer_benchmark(out, tiny_config(seeds=2, methods=["mattar"]), run_fn=fake_transfer_run, progress=False)
    folder = os.path.join(out, "runs", "mattar_seed1")
    os.remove(os.path.join(folder, "result.json"))  # as if it were running again
    assert claim_holder(folder) is None  # the finished runs left their claim files, unheld
    context = multiprocessing.get_context("spawn")
    taken = context.Event()
    holder = context.Process(target=hold_claim, args=(folder, 2.0, taken))
    holder.start()
    assert taken.wait(timeout=60)
    assert claim_holder(folder)["pid"] == holder.pid
    rows = {row["name"]: row for row in grid_status(out)["runs"]}
    assert rows["mattar_seed0"]["holder"] is None
    assert rows["mattar_seed1"]["state"] == "started"  # held, though it has written no progress yet
    assert f"(pid {holder.pid} on " in format_status(grid_status(out))
    holder.join(timeout=60)
    assert claim_holder(folder) is None
    assert "(pid " not in format_status(grid_status(out))


def test_two_processes_share_one_grid_and_each_run_is_done_once(tmp_path):
    config = tiny_config(seeds=3)
    alone = str(tmp_path / "alone")
    transfer_benchmark(alone, config, run_fn=fake_transfer_run, progress=False)

    shared = str(tmp_path / "shared")
    context = multiprocessing.get_context("spawn")
    workers = [context.Process(target=share_grid, args=(shared, config)) for _ in range(2)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(timeout=120)
    assert [worker.exitcode for worker in workers] == [0, 0]
    assert n_calls(shared) == 6  # 2 trained methods x 3 seeds, none twice
    assert {pid for runs in starts(shared).values() for pid, _ in runs} == {w.pid for w in workers}
    with open(os.path.join(alone, "report.md")) as f, open(os.path.join(shared, "report.md")) as g:
        assert g.read() == f.read()


def test_a_run_held_by_a_process_that_dies_is_run_by_the_one_waiting(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(runner, "HELD_POLL_S", 0.2)
    out = str(tmp_path / "grid")
    config = tiny_config(seeds=2, methods=["mattar"])
    context = multiprocessing.get_context("spawn")
    taken = context.Event()
    holder = context.Process(target=hold_claim, args=(os.path.join(out, "runs", "mattar_seed0"), 3.0, taken))
    holder.start()
    assert taken.wait(timeout=60)
    transfer_benchmark(out, config, run_fn=slow_fake_run, progress=False)
    holder.join(timeout=60)
    assert "mattar_seed0 is held by another process" in capsys.readouterr().out
    assert n_calls(out) == 2
    ran = starts(out)
    assert [pid for runs in ran.values() for pid, _ in runs] == [os.getpid()] * 2
    # seed 0 ran here once its holder had gone: the grid waited for it rather than skipping it or running it twice
    with open(os.path.join(out, "runs", "mattar_seed0", ENDED)) as f:
        assert ran["mattar_seed0"][0][1] >= float(f.read())


def test_a_finetune_grid_goes_on_with_the_seeds_whose_z_is_ready_while_another_process_holds_a_run(tmp_path, monkeypatch):
    """Learning from scratch w/ repr. needs its seed's fine-tuned z only: it must not wait for the other seeds'."""
    monkeypatch.setattr(runner, "HELD_POLL_S", 0.2)
    out = str(tmp_path / "finetune")
    config = {**tiny_config(seeds=2), "finetune_steps": 200}
    context = multiprocessing.get_context("spawn")
    taken = context.Event()
    # held until seed 0's learning from scratch w/ repr. has started (however loaded the machine is)
    until = os.path.join(out, "runs", "scratch_rep_seed0", PIDS)
    holder = context.Process(target=hold_claim, args=(os.path.join(out, "runs", "finetune_seed1"), 120.0, taken, until))
    holder.start()
    assert taken.wait(timeout=60)
    data = finetune_benchmark(out, config, run_fn=noted_finetune_run, progress=False)
    holder.join(timeout=60)
    ran = starts(out)
    assert all(len(runs) == 1 for runs in ran.values()) and len(ran) == 6  # every run once, here
    with open(os.path.join(out, "runs", "finetune_seed1", ENDED)) as f:
        held_until = float(f.read())
    # seed 0's learning from scratch w/ repr. ran while seed 1's fine-tuning was held; seed 1's after it ran
    assert ran["scratch_rep_seed0"][0][1] < held_until <= ran["finetune_seed1"][0][1] < ran["scratch_rep_seed1"][0][1]
    assert {r["spec"]["method"] for r in data["runs"]} == {"finetune", "scratch_no_rep", "scratch_rep"}
