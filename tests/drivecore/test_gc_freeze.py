import gc
import threading

from drivecore.gc_freeze import frozen_heap


def test_frozen_heap_freezes_for_the_block_and_only_the_outermost_exit_unfreezes():
    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    with frozen_heap():
        outer = gc.get_freeze_count()
        assert outer > 0
        with frozen_heap():
            pass
        assert gc.get_freeze_count() == outer  # the inner exit left the outer freeze alone
    assert gc.get_freeze_count() == 0


def test_frozen_heap_unfreezes_after_an_error_and_works_as_a_decorator():
    gc.unfreeze()

    @frozen_heap()
    def work() -> int:
        assert gc.get_freeze_count() > 0
        raise ValueError("boom")

    for _ in range(2):  # a decorator made from the context manager is reusable
        try:
            work()
        except ValueError:
            pass
        assert gc.get_freeze_count() == 0


def test_frozen_heap_from_several_threads():
    gc.unfreeze()
    inside = threading.Barrier(3)
    seen = []

    def run() -> None:
        with frozen_heap():
            inside.wait()
            seen.append(gc.get_freeze_count() > 0)
            inside.wait()

    ts = [threading.Thread(target=run) for _ in range(3)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert seen == [True, True, True]
    assert gc.get_freeze_count() == 0
