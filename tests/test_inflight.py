"""`rmjax.inflight.one_ahead`: call n + 1 is made before call n is handed out."""

from rmjax.inflight import one_ahead


def test_each_call_is_handed_out_after_the_next_is_made():
    events = []

    def calls(n):
        for i in range(n):
            events.append(f"d{i}")  # the dispatch
            yield i

    for i in one_ahead(calls(3)):
        events.append(f"r{i}")  # the host's read
    assert " ".join(events) == "d0 d1 r0 d2 r1 r2"
    events.clear()
    assert list(one_ahead(calls(1))) == [0] and events == ["d0"]
    assert list(one_ahead(calls(0))) == [] and list(one_ahead([None, 0])) == [None, 0]
