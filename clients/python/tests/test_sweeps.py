"""Sweeps against the server's /v1/sweeps endpoints (issue 16 §1).

Every test here is marked `sweeps`: they need a server with those endpoints, and run with
`pytest -m sweeps` (or with everything, once the server has them: .ci/python-client.sh runs
them when server/openapi.json lists /v1/sweeps). Nothing is faked: a server without the
endpoints fails them with a 404 `ApiError`. Every JSON field name they rely on is in
`shearflow._wire.SweepFields`.
"""

from __future__ import annotations

import itertools

import pytest

import shearflow
from shearflow._wire import SweepFields as F

from conftest import tiny_case

pytestmark = pytest.mark.sweeps

GRID = {"/fluid/de": [0.5, 1.0]}
ZIP = {"/fluid/alpha": [0.1, 0.3], "/run/t_end": [0.5, 1.0]}


def expected_members():
    """The product of the grid with the zip's rows taken in lockstep: 4 members."""
    rows = [dict(zip(ZIP, values)) for values in zip(*ZIP.values())]
    return [
        {"/fluid/de": de, **row} for de, row in itertools.product(GRID["/fluid/de"], rows)
    ]


def _key(parameters):
    return tuple(sorted((k, float(v)) for k, v in parameters.items()))


def test_a_sweep_runs_every_member_and_summarises_them(client):
    sweep = client.sweep(tiny_case("sweep-base"), grid=GRID, zip=ZIP, name="py-sweep")
    assert isinstance(sweep, shearflow.Sweep)
    members = sweep.members()
    assert sorted(_key(m[F.MEMBER_PARAMETERS]) for m in members) == sorted(
        _key(p) for p in expected_members()
    )
    assert sweep.wait(timeout=120) is sweep
    assert sweep.done()
    counts = sweep.counts()
    assert counts.get("succeeded") == 4, counts
    assert sum(counts.values()) == 4

    runs = sweep.runs()
    assert len({r.id for r in runs}) == 4
    for run in runs:
        assert run.state == "succeeded"
        series = run.series(pandas=False)
        # Each member ran its own t_end.
        assert series["t"][-1] == pytest.approx(run.parameters["/run/t_end"])

    table = sweep.summary(pandas=False)
    assert len(table[F.SUMMARY_STATE]) == 4
    assert set(table[F.SUMMARY_STATE]) == {"succeeded"}
    for pointer in [*GRID, *ZIP]:
        assert pointer in table, list(table)
    frame = sweep.summary()
    assert len(frame) == 4 and list(frame.columns) == list(table)

    assert sweep.id in [s.id for s in client.sweeps()]
    again = client.get_sweep(sweep.id)
    assert again.counts() == counts


def test_a_bad_sweep_is_refused_whole_with_every_problem(client):
    before = {r.id for r in client.runs()}
    with pytest.raises(shearflow.ApiError) as caught:
        client.sweep(
            tiny_case("bad-sweep"),
            grid={"/fluid/nope": [1, 2], "/fluid/de": [1.0, -1.0]},
        )
    e = caught.value
    assert e.status == 422, e
    text = str(e)
    assert "/fluid/nope" in text, text  # the unknown pointer
    assert "/fluid/de" in text, text  # the member that fails validation
    assert len(e.problems) >= 2, e.problems
    assert {r.id for r in client.runs()} == before  # nothing was queued


def test_a_sweep_with_an_idempotency_key(client):
    base = tiny_case("idem-sweep", t_end=0.2)
    first = client.sweep(base, grid={"/fluid/de": [0.5, 0.7]}, idempotency_key="py-sweep-1")
    again = client.sweep(base, grid={"/fluid/de": [0.5, 0.7]}, idempotency_key="py-sweep-1")
    assert again.id == first.id
    with pytest.raises(shearflow.ApiError) as caught:
        client.sweep(base, grid={"/fluid/de": [0.5, 0.9]}, idempotency_key="py-sweep-1")
    assert caught.value.status == 422
    first.wait(timeout=60)


def test_cancel_a_whole_sweep(idle_client):
    sweep = idle_client.sweep(tiny_case("cancel-sweep"), grid={"/fluid/de": [0.5, 0.6, 0.7]})
    assert sweep.counts().get("queued") == 3
    assert not sweep.done()
    with pytest.raises(TimeoutError):
        sweep.wait(timeout=0.5)
    sweep.cancel()
    sweep.wait(timeout=10)
    assert sweep.counts().get("cancelled") == 3
    assert {r.state for r in sweep.runs()} == {"cancelled"}


def test_a_missing_sweep_is_a_404(client):
    with pytest.raises(shearflow.ApiError) as caught:
        client.get_sweep(987654321)
    assert caught.value.status == 404
