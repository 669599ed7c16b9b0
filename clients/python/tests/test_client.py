"""The client against live `shearflow up` servers (conftest.py)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
import pytest

import shearflow
from shearflow._sse import Comment, RawEvent, SseDecoder, decode_all

from conftest import REPO, TINY_TOML, CuttingProxy, tiny_case

SERIES_HEADER = ["t", "step", "wall_shear_stress", "n1", "max_divergence", "min_eig_b"]


def ids(events):
    return [e.id for e in events]


# -- submit ---------------------------------------------------------------------------


def test_submit_a_dict_wait_and_read_the_series(client):
    run = client.submit(tiny_case("dict", t_end=1.0, sample_every=0.1))
    assert isinstance(run.id, int) and run.id >= 1
    assert run.info["state"] in ("queued", "running", "succeeded")
    assert run.wait(timeout=60) is run
    assert run.state == "succeeded"
    assert run.outcome == {"reason": "completed"}
    assert run.name == "dict"

    frame = run.series()
    assert list(frame.columns) == SERIES_HEADER
    assert frame["t"].iloc[0] == 0.0 and frame["t"].iloc[-1] == pytest.approx(1.0)
    plain = run.series(pandas=False)
    assert list(plain) == SERIES_HEADER
    assert plain["step"] == frame["step"].tolist()
    assert all(isinstance(s, int) for s in plain["step"])
    assert plain["wall_shear_stress"] == frame["wall_shear_stress"].tolist()
    # Rows and values are those of the file itself.
    lines = run.text("series.csv").splitlines()
    assert lines[0].split(",") == SERIES_HEADER and len(lines) - 1 == len(frame)


def test_without_pandas_series_is_a_dict_of_columns(client, monkeypatch):
    run = client.submit(tiny_case("no-pandas", t_end=0.5)).wait(timeout=60)
    with_pandas = run.series()
    monkeypatch.setitem(sys.modules, "pandas", None)  # `import pandas` now fails
    plain = run.series()
    assert isinstance(plain, dict) and list(plain) == SERIES_HEADER
    assert plain["t"] == with_pandas["t"].tolist()
    with pytest.raises(ImportError):
        run.series(pandas=True)


def test_toml_json_and_dict_are_the_same_case(client, tmp_path):
    toml_path = tmp_path / "tiny.toml"
    toml_path.write_text(TINY_TOML)
    json_path = tmp_path / "tiny.json"
    json_path.write_text(json.dumps(tiny_case("tiny")))
    hashes = {
        client.submit(toml_path).info["case_hash"],
        client.submit(str(json_path)).info["case_hash"],
        client.submit(tiny_case("tiny")).info["case_hash"],
    }
    assert len(hashes) == 1, hashes


def test_an_example_file_runs_as_written(client):
    run = client.submit(REPO / "examples" / "newtonian-startup.toml").wait(timeout=60)
    assert run.state == "succeeded"
    # The example's claim: by t = 0.5 the wall shear stress is 1 (to about 1e-4).
    assert run.series(pandas=False)["wall_shear_stress"][-1] == pytest.approx(1.0, abs=1e-3)


def test_idempotency_key(client):
    case = tiny_case("idem")
    first = client.submit(case, idempotency_key="pyclient-idem-1")
    again = client.submit(case, idempotency_key="pyclient-idem-1")
    other = client.submit(case, idempotency_key="pyclient-idem-2")
    assert again.id == first.id and other.id != first.id
    with pytest.raises(shearflow.ApiError) as caught:
        client.submit(tiny_case("idem", t_end=2.0), idempotency_key="pyclient-idem-1")
    assert caught.value.status == 422
    assert caught.value.type == "/problems/idempotency-key-reused"
    with pytest.raises(ValueError):
        client.submit(case, idempotency_key="schlüssel")


def test_an_invalid_case_raises_with_every_problem(client):
    with pytest.raises(shearflow.ApiError) as caught:
        client.submit(tiny_case("bad", de=-1.0, alpha=2.0))
    e = caught.value
    assert e.status == 422 and e.type == "/problems/invalid-case" and e.kind == "invalid-case"
    assert [p.pointer for p in e.problems] == ["/fluid/de", "/fluid/alpha"]
    assert "got -1.0" in e.problems[0].message
    assert e.body["problems"][1]["pointer"] == "/fluid/alpha"
    assert "/fluid/de" in str(e) and "/fluid/alpha" in str(e)


def test_a_bad_case_file(client, tmp_path):
    broken = tmp_path / "broken.json"
    broken.write_text('{"name": "x",')
    with pytest.raises(shearflow.ApiError) as caught:
        client.submit(broken)
    assert caught.value.status == 400 and caught.value.kind == "bad-request"
    assert "line 1" in caught.value.problems[0].message

    dated = tmp_path / "dated.toml"
    dated.write_text(TINY_TOML.replace("t_end = 1.0", "t_end = 1979-05-27"))
    with pytest.raises(shearflow.ApiError) as caught:
        client.submit(dated)
    assert [p.pointer for p in caught.value.problems] == ["/run/t_end"]

    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("name = \n")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        client.submit(bad_toml)
    with pytest.raises(ValueError, match=r"ends in \.toml or \.json"):
        client.submit(tmp_path / "case.yaml")
    with pytest.raises(FileNotFoundError):
        client.submit(tmp_path / "missing.toml")
    with pytest.raises(TypeError, match="json.loads"):
        client.submit(json.dumps(tiny_case()))
    with pytest.raises(ValueError, match="NaN"):
        client.submit(tiny_case(de=float("nan")))


def test_a_finished_run_is_extended_to_a_later_end(client):
    """`extend` queues a new run that names the first and resumes from its newest checkpoint
    before its end; its series goes on to the new end and repeats the first run's rows."""
    case = tiny_case("extended", t_end=2.5, sample_every=0.1)
    case["run"]["checkpoint_every"] = 1.0
    first = client.submit(case).wait(timeout=60)
    assert first.state == "succeeded"
    longer = first.extend(5.0, idempotency_key="pyclient-extend-1")
    assert longer.id != first.id and longer.info["extends"] == first.id
    assert first.extend(5.0, idempotency_key="pyclient-extend-1").id == longer.id
    assert longer.wait(timeout=60).state == "succeeded"
    resumed = longer.refresh()["attempts"][0]["resumed_from"]
    assert resumed["t"] == pytest.approx(2.0, abs=0.1)  # the step nearest t = 2
    a, b = first.series(pandas=False), longer.series(pandas=False)
    assert b["t"][-1] == pytest.approx(5.0)
    # the rows before the first run's last one are the first run's, bit for bit
    n = len(a["t"]) - 1
    assert all(b[k][:n] == a[k][:n] for k in a)
    with pytest.raises(shearflow.ApiError) as caught:
        first.extend(2.0)
    assert caught.value.status == 422
    assert any(p.pointer == "/run/t_end" for p in caught.value.problems)


def test_a_missing_run_is_a_404(client):
    with pytest.raises(shearflow.ApiError) as caught:
        client.get_run(987654321)
    assert caught.value.status == 404 and caught.value.type == "/problems/not-found"
    with pytest.raises(shearflow.ApiError) as caught:
        list(shearflow.Run(client, 987654321).events())
    assert caught.value.status == 404
    with pytest.raises(ValueError):
        shearflow.Run(client, 0)


def test_runs_lists_every_page(client):
    made = {client.submit(tiny_case(f"list-{i}", t_end=0.1)).id for i in range(3)}
    listed = {r.id for r in client.runs(page_size=1)}
    assert made <= listed
    for run in client.runs(state="succeeded"):
        assert run.info["state"] == "succeeded"
    with pytest.raises(shearflow.ApiError) as caught:
        list(client.runs(state="sleeping"))
    assert caught.value.status == 400 and caught.value.problems[0].pointer == "/state"


# -- events -----------------------------------------------------------------------------


def test_events_from_the_start_and_after_an_id(client):
    run = client.submit(tiny_case("events", t_end=1.0, sample_every=0.1)).wait(timeout=60)
    events = list(run.events())
    assert ids(events) == list(range(1, len(events) + 1))
    assert events[0].kind == "state" and events[0].data["to"] == "queued"
    assert events[-1].is_end and events[-1].data["state"] == "succeeded"
    progress = [e.data for e in events if e.kind == "progress"]
    series = run.series(pandas=False)
    assert [p["t"] for p in progress] == pytest.approx(series["t"])
    assert [p["step"] for p in progress] == series["step"]
    assert list(run.progress()) == progress
    assert list(run.events(after=5)) == events[5:]
    assert list(run.events(after=events[-1].id)) == []


def test_events_reconnect_without_losing_or_repeating_one(client, server):
    """The proxy breaks each event stream after a few kB, mid-event as often as not: the
    events that arrive through it, over many connections, are exactly the server's log, and
    each reconnect asks for the events after the last one delivered."""
    run = client.submit(tiny_case("reconnect", t_end=40.0, sample_every=0.1))
    assert run.state in ("queued", "running")  # followed live, not replayed
    proxy = CuttingProxy(server.url, budgets=[3001, 4096, 5555, 6007])
    transport = httpx.HTTPTransport(limits=httpx.Limits(max_keepalive_connections=0))
    try:
        with shearflow.Client(proxy.url, transport=transport) as through:
            followed = list(shearflow.Run(through, run.id).events(timeout=60))
    finally:
        proxy.close()
    assert run.state == "succeeded"
    whole = list(run.events())
    assert followed == whole
    assert len(whole) > 400
    heads = proxy.event_heads()
    assert proxy.cuts >= 10 and len(heads) >= proxy.cuts
    asked = [_last_event_id(h) for h in heads]
    assert asked[0] is None
    # Every reconnect resumes at an event boundary the client had delivered, in order.
    resumed = [a for a in asked[1:] if a is not None]
    assert len(resumed) >= 10
    assert resumed == sorted(resumed) and len(set(resumed)) == len(resumed)
    assert set(resumed) <= set(ids(whole))


def test_events_of_a_finished_run_reconnect_too(client, server):
    run = client.submit(tiny_case("replay", t_end=5.0, sample_every=0.05)).wait(timeout=60)
    whole = list(run.events())
    proxy = CuttingProxy(server.url, budgets=[2000, 2777])
    transport = httpx.HTTPTransport(limits=httpx.Limits(max_keepalive_connections=0))
    try:
        with shearflow.Client(proxy.url, transport=transport) as through:
            followed = list(shearflow.Run(through, run.id).events(timeout=60))
    finally:
        proxy.close()
    assert followed == whole and proxy.cuts >= 5


class _Unavailable(httpx.BaseTransport):
    """The real transport, except that the first `n` event-stream requests get the 503 a
    proxy answers while the server restarts."""

    def __init__(self, n: int) -> None:
        self.inner = httpx.HTTPTransport()
        self.left = n
        self.refused = 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/events") and self.left > 0:
            self.left -= 1
            self.refused += 1
            return httpx.Response(503, text="<html>upstream restarting</html>",
                                  headers={"content-type": "text/html"})
        return self.inner.handle_request(request)


def test_events_retry_a_proxy_503_but_not_a_404(client, server):
    run = client.submit(tiny_case("unavailable", t_end=0.5)).wait(timeout=60)
    flaky = _Unavailable(3)
    with shearflow.Client(server.url, transport=flaky) as through:
        started = time.monotonic()
        assert list(shearflow.Run(through, run.id).events(timeout=30)) == list(run.events())
        assert flaky.refused == 3
        assert time.monotonic() - started < 5  # 0, 0.1, 0.2 s of backoff
        with pytest.raises(shearflow.ApiError) as caught:
            list(shearflow.Run(through, 987654321).events(timeout=30))
        assert caught.value.status == 404


def _last_event_id(head: str):
    for line in head.split("\r\n")[1:]:
        name, _, value = line.partition(":")
        if name.strip().lower() == "last-event-id":
            return int(value.strip())
    return None


def test_a_lost_server_raises_connection_lost(binary, tmp_path):
    from conftest import Server

    s = Server(binary, tmp_path / "data", workers=0)
    try:
        with shearflow.Client(s.url) as c:
            run = c.submit(tiny_case("lost"))
            stream = run.events()
            first = next(stream)
            assert first.id == 1
            stream.close()  # the server's graceful stop waits for open streams
            s.stop()
            started = time.monotonic()
            with pytest.raises(shearflow.ConnectionLost) as caught:
                # A generator's arguments were bound at the call: shorten the window here.
                list(run.events(after=1, reconnect_window=1.0))
            assert caught.value.last_event_id == 1
            assert time.monotonic() - started < 10
    finally:
        s.stop()


def test_wait_times_out_then_cancel_ends_the_run(idle_client):
    run = idle_client.submit(tiny_case("queued"))
    started = time.monotonic()
    with pytest.raises(TimeoutError):
        run.wait(timeout=1.5)
    elapsed = time.monotonic() - started
    assert 1.5 <= elapsed < 3.0, elapsed
    assert run.state == "queued"
    assert run.cancel().info["state"] == "cancelled"
    assert run.wait(timeout=5).state == "cancelled"
    events = list(run.events())
    assert events[-1].is_end and events[-1].data["state"] == "cancelled"
    with pytest.raises(shearflow.ApiError) as caught:
        run.resume()
    assert caught.value.status == 409 and caught.value.kind == "no-checkpoint"
    # told to start again instead, it is queued again as the same run
    assert run.resume(or_start=True).info["state"] == "queued"
    assert run.cancel().info["state"] == "cancelled"


def test_a_resumed_run_is_followed_past_its_first_end(binary, tmp_path):
    """Cancelled after its first checkpoint and resumed: the log has two `end` events, and
    both `wait()` and `events()` follow the second attempt past the first one."""
    from conftest import Server

    # A short lease: the worker heartbeats every 0.2 s, so a cancel lands at once.
    s = Server(binary, tmp_path / "data", workers=1, args=["--lease-ttl", "0.6"])
    try:
        with shearflow.Client(s.url) as c:
            case = tiny_case("resumed", t_end=100.0, sample_every=0.5)
            case["run"]["checkpoint_every"] = 1.0
            run = c.submit(case)
            for event in run.events(timeout=60):
                if event.kind == "checkpoint":
                    run.cancel()
                    break
            assert run.wait(timeout=60).state == "cancelled"
            first = list(run.events())
            assert first[-1].is_end and first[-1].data["state"] == "cancelled"
            assert run.resume().info["state"] == "queued"
            assert run.wait(timeout=60).state == "succeeded"
            whole = list(run.events())
            assert whole[: len(first)] == first
            assert ids(whole) == list(range(1, len(whole) + 1))
            ends = [e.data["state"] for e in whole if e.is_end]
            assert ends == ["cancelled", "succeeded"]
            assert any(e.kind == "restored" for e in whole[len(first):])
            assert list(run.events(after=first[-1].id)) == whole[len(first):]
            assert run.series(pandas=False)["t"][-1] == pytest.approx(100.0)
    finally:
        s.stop()


# -- outputs -----------------------------------------------------------------------------


def test_download_checks_size_and_hash(client, tmp_path):
    import blake3

    run = client.submit(tiny_case("download")).wait(timeout=60)
    listed = {a["name"]: a for a in run.artifacts()}
    assert {"series.csv", "provenance.json"} <= set(listed)
    for name in ("series.csv", "provenance.json"):
        path = run.download(name, tmp_path / "out")
        assert path == tmp_path / "out" / name
        data = path.read_bytes()
        assert len(data) == listed[name]["bytes"]
        assert "blake3:" + blake3.blake3(data).hexdigest() == listed[name]["blake3"]
    assert json.loads((tmp_path / "out" / "provenance.json").read_text())
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["provenance.json", "series.csv"]

    with pytest.raises(shearflow.ApiError) as caught:
        run.download("particles.csv", tmp_path / "out")
    assert caught.value.status == 404
    for bad in ("../series.csv", "a/b", "", "..", "x\ny"):
        with pytest.raises(ValueError):
            run.download(bad, tmp_path / "out")
    assert not (tmp_path / "out" / "particles.csv").exists()


class _Corrupting(httpx.BaseTransport):
    """The real transport, with one byte of every artifact answer flipped on the way."""

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if "/artifacts/" not in request.url.path:
            return response
        body = bytearray(response.read())
        body[0] ^= 1
        return httpx.Response(response.status_code, headers=response.headers, content=bytes(body))


def test_a_corrupt_download_raises_and_leaves_no_file(client, server, tmp_path):
    run = client.submit(tiny_case("corrupt")).wait(timeout=60)
    with shearflow.Client(server.url, transport=_Corrupting()) as bad:
        with pytest.raises(shearflow.IntegrityError, match="hashes to"):
            shearflow.Run(bad, run.id).download("series.csv", tmp_path)
    assert list(tmp_path.iterdir()) == []


# -- tokens -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def token_server(binary, tmp_path_factory):
    from conftest import Server

    data = tmp_path_factory.mktemp("tokens") / "data"
    token = subprocess.run(
        [binary, "token", "create", "--name", "alice", "--role", "user", "--data", str(data)],
        check=True, capture_output=True, text=True,
    ).stdout.strip()
    assert token.startswith("sf_")
    s = Server(binary, data, workers=0)
    yield s, token
    s.stop()


def test_tokens(token_server, monkeypatch):
    s, token = token_server
    monkeypatch.delenv("SHEARFLOW_TOKEN", raising=False)
    with shearflow.Client(s.url) as anonymous:
        with pytest.raises(shearflow.ApiError) as caught:
            anonymous.submit(tiny_case("anon"))
        assert caught.value.status == 401 and caught.value.kind == "unauthorized"
    with shearflow.Client(s.url, token="sf_" + "0" * 64) as wrong:
        with pytest.raises(shearflow.ApiError) as caught:
            list(wrong.runs())
        assert caught.value.status == 401
    with shearflow.Client(s.url, token=token) as alice:
        run = alice.submit(tiny_case("alice"))
        assert run.info["owner"] == "alice"
        assert [r.id for r in alice.runs()] == [run.id]
        kinds = []
        with pytest.raises(TimeoutError):
            for event in run.events(timeout=0.5):  # queued: no worker here
                kinds.append(event.kind)
        assert kinds == ["state"]
    monkeypatch.setenv("SHEARFLOW_TOKEN", token)
    with shearflow.Client(s.url) as from_env:
        assert from_env.get_run(run.id).info["owner"] == "alice"
    with pytest.raises(ValueError):
        shearflow.Client(s.url, token="sf_\u00e9")
    with pytest.raises(ValueError):
        shearflow.Client("127.0.0.1:8640")


# -- the SSE decoder ----------------------------------------------------------------------

STREAM = (
    b"\xef\xbb\xbfid: 1\r\nevent: state\r\ndata: {\"a\":1}\r\n\r\n"
    b": keep-alive\n\n"
    b"id: 2\revent: progress\rdata: line one\rdata: line two\r\r"
    b"id:3\nevent:end\ndata:{}\nretry: 10\nunknown: x\n\n"
    b"id: 4\ndata: never closed\n"
)


def _items(items):
    return [(type(i).__name__, getattr(i, "text", None) or (i.id, i.event, i.data)) for i in items]


def test_sse_decoder_at_every_split():
    expected = [
        ("RawEvent", ("1", "state", '{"a":1}')),
        ("Comment", " keep-alive"),
        ("RawEvent", ("2", "progress", "line one\nline two")),
        ("RawEvent", ("3", "end", "{}")),
    ]
    assert _items(decode_all([STREAM])) == expected
    for cut in range(1, len(STREAM)):
        assert _items(decode_all([STREAM[:cut], STREAM[cut:]])) == expected, cut
    assert _items(decode_all([bytes([b]) for b in STREAM])) == expected
    decoder = SseDecoder()
    assert decoder.feed(b"data: x\n") == [] and decoder.close() == []
    assert isinstance(decode_all([b"data: y\n\n"]).__next__(), RawEvent)
    assert isinstance(next(iter(decode_all([b":c\n"]))), Comment)
