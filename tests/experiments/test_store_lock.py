"""experiments.train.store_lock: processes that make one store take turns."""

import threading
import time

from experiments import train as train_main


def test_a_second_holder_waits_for_the_first(tmp_path):
    path = str(tmp_path / "data" / "task.zarr")
    order, first_in = [], threading.Event()

    def first():
        with train_main.store_lock(path):
            first_in.set()
            time.sleep(0.3)
            order.append("first out")

    def second():
        first_in.wait()
        with train_main.store_lock(path):
            order.append("second in")

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert order == ["first out", "second in"]
    assert (tmp_path / "data" / "task.zarr.lock").exists()


def test_other_stores_do_not_wait(tmp_path):
    with train_main.store_lock(str(tmp_path / "a.zarr")):
        done = threading.Event()

        def other():
            with train_main.store_lock(str(tmp_path / "b.zarr")):
                done.set()

        thread = threading.Thread(target=other)
        thread.start()
        assert done.wait(timeout=5)
        thread.join()
