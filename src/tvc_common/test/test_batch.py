import io
import os
import time

import numpy as np
import pytest

from tvc_common.batch import BatchError, Failed, failures, run_batch
from tvc_common.progress import Progress

#: wall seconds a worker waits for another's marker before giving up (a hang fails)
WAIT = 60.0


def seeded_work(item):
    """A little real work whose draws come from the item's own seed."""
    rng = np.random.default_rng(item["seed"])
    a = rng.normal(size=(40, 40))
    return {"seed": item["seed"], "eig": np.sort(np.linalg.eigvals(a + a.T).real),
            "draw": rng.uniform(size=5)}


def wait_for_later_item(item):
    """Item 0 finishes only after the batch has reported item 1's result (the caller's
    ``on_result`` writes the marker file): with two workers the completion order is not the
    item order, whatever the machine's load."""
    i, marker = item
    if i == 0:
        deadline = time.monotonic() + WAIT
        while not os.path.exists(marker):
            if time.monotonic() > deadline:
                raise TimeoutError("item 1 never finished")
            time.sleep(0.01)
    return i * 10


def fails_on_two(i):
    if i == 2:
        raise ValueError(f"item {i}\n  is bad")
    return i * i


class Unpicklable(Exception):
    def __reduce__(self):
        raise TypeError("cannot pickle this")


def fails_unpicklably(i):
    if i == 1:
        raise Unpicklable("held a lock")
    return i


def dies_on_one(i):
    if i == 1:
        os._exit(3)          # the worker process dies under the item
    return i


def pid(_):
    return os.getpid()


def test_results_in_item_order_whatever_order_they_finish(tmp_path):
    marker = tmp_path / "one_done"
    finished = []

    def reported(i, result):
        finished.append(i)
        if i == 1:
            marker.write_text("done")

    items = [(i, str(marker)) for i in range(4)]
    out = run_batch(wait_for_later_item, items, jobs=2, on_result=reported)
    assert out == [0, 10, 20, 30]
    assert sorted(finished) == [0, 1, 2, 3]
    assert finished.index(1) < finished.index(0)     # item 1 finished first, reported first


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_failing_item_is_captured_and_the_batch_goes_on(jobs):
    out = run_batch(fails_on_two, range(5), jobs=jobs, names=[f"r{i}" for i in range(5)])
    assert [out[i] for i in (0, 1, 3, 4)] == [0, 1, 9, 16]
    bad = out[2]
    assert isinstance(bad, Failed) and failures(out) == [bad]
    assert (bad.index, bad.name) == (2, "r2")
    assert bad.error == "ValueError: item 2 is bad"          # one line
    assert "Traceback" in bad.detail and "fails_on_two" in bad.detail
    assert isinstance(bad.exception, ValueError)
    with pytest.raises(ValueError, match="item 2"):
        bad.reraise()


def test_an_exception_that_does_not_pickle_still_fails_only_its_item():
    out = run_batch(fails_unpicklably, range(3), jobs=2)
    assert out[0] == 0 and out[2] == 2
    assert isinstance(out[1], Failed) and out[1].exception is None
    assert out[1].error == "Unpicklable: held a lock"
    with pytest.raises(BatchError, match="held a lock"):
        out[1].reraise()


def test_a_worker_that_dies_fails_its_item_without_hanging_the_batch():
    out = run_batch(dies_on_one, range(3), jobs=2, start="spawn")
    assert isinstance(out[1], Failed) and "worker process" in out[1].error
    # the others either ran or failed with the broken pool, each in its own place
    assert all(r == i or isinstance(r, Failed) for i, r in enumerate(out))


def test_serial_and_two_workers_give_the_same_results():
    items = [{"seed": s} for s in (3, 1, 4, 1, 5, 9)]
    serial = run_batch(seeded_work, items, jobs=1)
    for start in ("spawn", "fork"):
        parallel = run_batch(seeded_work, items, jobs=2, start=start)
        assert len(parallel) == len(serial)
        for a, b in zip(serial, parallel):
            assert a["seed"] == b["seed"]
            np.testing.assert_array_equal(a["eig"], b["eig"])
            np.testing.assert_array_equal(a["draw"], b["draw"])
    # the two items of seed 1 are the same run; different seeds are not
    np.testing.assert_array_equal(serial[1]["draw"], serial[3]["draw"])
    assert not np.array_equal(serial[0]["draw"], serial[1]["draw"])


def test_jobs_1_runs_here_and_fresh_gives_each_item_its_own_process():
    assert run_batch(pid, range(3), jobs=1) == [os.getpid()] * 3
    pids = run_batch(pid, range(3), jobs=1, fresh=True)
    assert os.getpid() not in pids and len(set(pids)) == 3
    with pytest.raises(BatchError, match="spawn"):
        run_batch(pid, range(2), fresh=True, start="fork")


class _Tty(io.StringIO):
    def isatty(self):
        return True


@pytest.mark.parametrize("jobs", [1, 2])
def test_progress_is_told_of_every_item(jobs):
    stream = _Tty()
    with Progress(4, label="items", stream=stream, refresh=None, width=200) as progress:
        run_batch(fails_on_two, range(4), jobs=jobs, progress=progress,
                  names=[f"rec{i}" for i in range(4)], work=[1, 2, 3, 4])
        assert progress.done_items == 4 and progress.done_work == 10
        assert progress.parallel == jobs
    text = stream.getvalue()
    assert "items: 4/4 done" in text
    if jobs == 1:
        assert "(rec0)" in text          # the item under way is named while it runs


def test_empty_batch_and_mismatched_names():
    assert run_batch(pid, [], jobs=2) == []
    with pytest.raises(ValueError, match="names"):
        run_batch(pid, [1, 2], names=["a"])
