"""How many worker processes a stage may start (``kept_lib.engine.parallel.local_process_count``)."""

from __future__ import annotations

from kept_lib.engine.parallel import MAX_LOCAL_PROCESSES, local_process_count


def test_local_process_count(monkeypatch):
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert local_process_count(None) == MAX_LOCAL_PROCESSES  # the machine's cores, capped
    assert local_process_count(7) == 7  # an explicit count is taken as given
    assert local_process_count(None, "dask") == 1 and local_process_count(7, "dask") == 1  # a Dask worker is a daemon
    monkeypatch.setattr("os.cpu_count", lambda: None)
    assert local_process_count(None) == 1
