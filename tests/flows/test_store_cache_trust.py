"""Nothing in a store runs code (issue 20, point 1): Prefect result records planted in a store are never read.

A Prefect result record names its own serializer, and Prefect honours ``pickle``. Until the stage tasks
stopped persisting results (tasks/stage_tasks.py: ``NO_CACHE``, ``persist_result=False``), a record planted at
``<store>/_prefect/results-v1/kept-v1-<stage>-<key>`` was unpickled on the next cached run. These tests plant
such a record, whose payload creates a marker file when unpickled, for every stage, in the store and in
Prefect's own default result storage, and check that a run, with or without a Prefect server, creates no
marker and reuses every stage from the store's manifests.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from _inprocess import ASSETS, NO_DELAY, TOY, build_toy_store, isolate_env, kept_main, stage_lines

# The cache-key names the stage tasks used (tasks/stage_tasks.py before the store became the only cache).
OLD_CACHE_DIR = ("_prefect", "results-v1")


class CreatesMarker:
    """Unpickling this runs ``open(marker, "w")``: any code could stand in its place."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def plant_pickle_records(store: Path, prefect_home: Path, keys: dict[str, str], marker: Path) -> list[Path]:
    """A pickle result record per stage wherever Prefect would look: the store's old cache folder and
    Prefect's default result storage (``$PREFECT_HOME/storage``)."""
    from prefect._internal.result_records import ResultRecord, ResultRecordMetadata
    from prefect.serializers import PickleSerializer

    planted = []
    for folder in (store.joinpath(*OLD_CACHE_DIR), prefect_home / "storage"):
        folder.mkdir(parents=True, exist_ok=True)
        for stage, key in keys.items():
            path = folder / f"kept-v1-{stage}-{key}"
            meta = ResultRecordMetadata(storage_key=str(path), serializer=PickleSerializer(picklelib="pickle"))
            path.write_bytes(ResultRecord(metadata=meta, result=CreatesMarker(marker)).serialize())
            planted.append(path)
    return planted


@pytest.fixture
def toy_store(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ASSETS))
    store, home = tmp_path / "store", tmp_path / "prefect-home"
    keys = build_toy_store(store)
    marker = tmp_path / "code-ran"
    planted = plant_pickle_records(store, home, keys, marker)
    assert b'"type":"pickle"' in planted[0].read_bytes()  # a real pickle record, as Prefect writes them
    return store, home, keys, marker


def test_planted_pickle_records_are_never_read_by_a_cached_run(toy_store, monkeypatch, capfd):
    store, home, keys, marker = toy_store
    isolate_env(monkeypatch, store, home)
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY)
    assert rc == 0, err
    assert not marker.exists()
    assert stage_lines(err) == {stage: "reused" for stage in keys}


@pytest.mark.slow
@pytest.mark.prefect
def test_planted_pickle_records_are_never_read_through_prefect(toy_store, monkeypatch, capfd):
    """With a Prefect server configured every run goes through the flow and its stage tasks."""
    from _smoke import SHARED_SERVER

    store, home, keys, marker = toy_store
    url = SHARED_SERVER.url()
    if url is None:
        pytest.skip("no Prefect server for this session")
    isolate_env(monkeypatch, store, home, api_url=url)
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY, api_url=url)
    assert rc == 0, err
    assert not marker.exists()
    assert stage_lines(err) == {stage: "reused" for stage in keys}
    rc, out, err = kept_main(capfd, "run", "--pipeline", TOY, *NO_DELAY, "--force", "double", api_url=url)
    assert rc == 0, err
    assert not marker.exists()
    assert stage_lines(err) == {"source": "reused", "double": "forced", "total": "reused"}  # same key: reused
