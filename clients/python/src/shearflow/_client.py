"""`Client` and `Run`: submit cases, follow runs over server-sent events, fetch outputs."""

from __future__ import annotations

import itertools
import json
import os
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Union

import httpx

from . import _wire as wire
from ._cases import CaseLike, case_body, dumps, load_case
from ._errors import ApiError, ConnectionLost, IntegrityError, ShearflowError
from ._sse import RawEvent, SseDecoder
from ._sweep import Sweep
from ._tables import table

__version__ = "0.1.0"

# Statuses of a proxy or a server that is restarting: an event stream reconnects after them.
_RETRY_STATUSES = frozenset({502, 503, 504})


def _check_header_value(value: str, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string")
    if not value.isascii() or any(not c.isprintable() for c in value):
        raise ValueError(f"{what} must be printable ASCII")
    return value


def _safe_file_name(name: str) -> bool:
    """One plain path component without control characters (as `shearflow fetch` checks)."""
    return (
        isinstance(name, str)
        and name not in ("", ".", "..")
        and "/" not in name
        and "\\" not in name
        and "\0" not in name
        and all(c.isprintable() for c in name)
    )


class Client:
    """A connection to a shearflow server.

    `url` is the server's base URL (`http://127.0.0.1:8640`). `token` is a bearer token
    (`shearflow token create`); when it is None, `$SHEARFLOW_TOKEN` is used if set, as the CLI
    does, and no token is sent otherwise (the open loopback mode). `timeout` is the connect,
    read and write timeout of ordinary requests in seconds; `transport` is passed to
    `httpx.Client` (for tests or proxies).

    Use it as a context manager, or call `close()`.
    """

    def __init__(
        self,
        url: str,
        token: Optional[str] = None,
        *,
        timeout: float = 30.0,
        transport: Optional[httpx.BaseTransport] = None,
    ) -> None:
        if not isinstance(url, str) or not url.startswith(("http://", "https://")):
            raise ValueError(f"the server URL must start with http:// or https://, not {url!r}")
        if token is None:
            token = os.environ.get("SHEARFLOW_TOKEN") or None
        self.url = url.rstrip("/")
        headers = {"User-Agent": f"shearflow-python/{__version__}"}
        if token is not None:
            headers["Authorization"] = "Bearer " + _check_header_value(token, "the token")
        self.timeout = timeout
        self._http = httpx.Client(
            base_url=self.url + "/", headers=headers, timeout=timeout, transport=transport
        )

    # -- plumbing ---------------------------------------------------------------------

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.url!r})"

    @staticmethod
    def _path(template: str, **parts: Any) -> str:
        quoted = {k: urllib.parse.quote(str(v), safe="") for k, v in parts.items()}
        # Relative to the base URL, so that a server behind a path prefix works.
        return template.format(**quoted).lstrip("/")

    def request(
        self,
        method: str,
        path: str,
        *,
        body: Optional[bytes] = None,
        headers: Optional[Mapping[str, str]] = None,
        params: Optional[Mapping[str, Any]] = None,
    ) -> httpx.Response:
        """One request to a path of the API (`/v1/runs`, ...). An error status raises
        `ApiError`; transport errors are httpx's."""
        send_headers = dict(headers or {})
        if body is not None:
            send_headers.setdefault("Content-Type", "application/json")
        response = self._http.request(
            method, path.lstrip("/"), content=body, headers=send_headers, params=params
        )
        if response.status_code >= 400:
            raise ApiError.from_response(response)
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        response = self.request(method, path, **kwargs)
        try:
            return response.json()
        except ValueError as e:
            raise ShearflowError(
                f"{method} {response.request.url}: the answer is not JSON: {response.text[:200]!r}"
            ) from e

    # -- runs ---------------------------------------------------------------------------

    def health(self) -> Dict[str, Any]:
        """`GET /healthz`: `{"status": "ok", "version": ...}`."""
        return self._json("GET", wire.HEALTH)

    def submit(self, case: CaseLike, *, idempotency_key: Optional[str] = None) -> "Run":
        """Submit a case: a dict (the JSON of docs/case-format.md) or a path to a `.toml` or
        `.json` case file. With `idempotency_key`, a repeated submission of the same case with
        the same key returns the same run instead of queueing another (the same key with
        another case: `ApiError` 422 `idempotency-key-reused`). A case the server refuses
        raises `ApiError` 422 with every problem and its JSON pointer."""
        headers = {"Content-Type": "application/json"}
        if idempotency_key is not None:
            headers[wire.IDEMPOTENCY_KEY] = _check_header_value(
                idempotency_key, "the Idempotency-Key"
            )
        view = self._json("POST", wire.RUNS, body=case_body(case), headers=headers)
        return Run(self, view["id"], view)

    def get_run(self, run_id: int) -> "Run":
        """The run `run_id` (`ApiError` 404 when there is none visible to this token)."""
        run = Run(self, run_id)
        run.refresh()
        return run

    def runs(self, state: Optional[str] = None, *, page_size: int = 100) -> Iterator["Run"]:
        """Every run visible to this token, newest first (pages are fetched as needed);
        `state` keeps those in one state (`queued`, `running`, `succeeded`, `failed`,
        `cancelled`)."""
        params: Dict[str, Any] = {"limit": page_size}
        if state is not None:
            params["state"] = state
        while True:
            page = self._json("GET", wire.RUNS, params=params)
            for view in page["runs"]:
                yield Run(self, view["id"], view)
            cursor = page.get("next_cursor")
            if not cursor:
                return
            params["cursor"] = cursor

    # -- sweeps -------------------------------------------------------------------------

    def sweep(
        self,
        base: CaseLike,
        grid: Optional[Mapping[str, Sequence[Any]]] = None,
        zip: Optional[Mapping[str, Sequence[Any]]] = None,
        seeds: Optional[Sequence[int]] = None,
        *,
        name: Optional[str] = None,
        idempotency_key: Optional[str] = None,
    ) -> "Sweep":
        """Submit a sweep: `base` (a case, as for `submit`) varied over `grid` (JSON pointer
        into the case → values; every combination) and `zip` (pointer → values, all of one
        length, taken in lockstep), and repeated for each of `seeds`. The server refuses a bad
        sweep whole (`ApiError` 422 listing every problem)."""
        f = wire.SweepFields
        document: Dict[str, Any] = {f.BASE: load_case(base)}
        if grid is not None:
            document[f.GRID] = {k: list(v) for k, v in grid.items()}
        if zip is not None:
            document[f.ZIP] = {k: list(v) for k, v in zip.items()}
        if seeds is not None:
            document[f.SEEDS] = list(seeds)
        if name is not None:
            document[f.NAME] = name
        headers = {"Content-Type": "application/json"}
        if idempotency_key is not None:
            headers[wire.IDEMPOTENCY_KEY] = _check_header_value(
                idempotency_key, "the Idempotency-Key"
            )
        response = self.request(
            "POST", wire.SWEEPS, body=dumps(document, "the sweep"), headers=headers
        )
        return Sweep._from_created(self, response)

    def get_sweep(self, sweep_id: Union[int, str]) -> "Sweep":
        """The sweep `sweep_id` (`ApiError` 404 when there is none)."""
        sweep = Sweep(self, sweep_id)
        sweep.refresh()
        return sweep

    def sweeps(self) -> List["Sweep"]:
        """The sweeps visible to this token (`GET /v1/sweeps`, every page)."""
        f = wire.SweepFields
        params: Dict[str, Any] = {}
        out: List[Sweep] = []
        while True:
            page = self._json("GET", wire.SWEEPS, params=params)
            items = page[f.LIST] if isinstance(page, dict) else page
            out.extend(Sweep(self, view[f.ID], view) for view in items)
            cursor = page.get(f.NEXT_CURSOR) if isinstance(page, dict) else None
            if not cursor:
                return out
            params["cursor"] = cursor


@dataclass(frozen=True)
class Event:
    """One event of a run's log: `id` (its sequence number, from 1), `kind` (`state`,
    `progress`, `cancel_requested`, `artifact`, `checkpoint`, `checkpoint_skipped`,
    `restored`, `end`) and `data` (the event's JSON, docs/service.md)."""

    id: int
    kind: str
    data: Any

    @property
    def is_end(self) -> bool:
        return self.kind == "end"


class Run:
    """A run on the server. `id` is its number; `info` is the run's document (`RunView` of
    the OpenAPI description) as last fetched; `state` and `outcome` ask the server."""

    def __init__(self, client: Client, run_id: int, info: Optional[Dict[str, Any]] = None):
        if isinstance(run_id, bool) or not isinstance(run_id, int) or run_id < 1:
            raise ValueError(f"a run id is a positive integer, not {run_id!r}")
        self.client = client
        self.id = run_id
        self.info: Dict[str, Any] = info or {}
        # Set on the members of a sweep: the values of the sweep's pointers for this run.
        self.parameters: Optional[Dict[str, Any]] = None
        # Seconds of silence after which an event stream is taken for dead (the server sends
        # a keep-alive every 4 s).
        self.stream_read_timeout = 30.0

    def __repr__(self) -> str:
        state = self.info.get("state", "?")
        return f"<Run {self.id} {state}>"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Run) and other.id == self.id and other.client is self.client

    def __hash__(self) -> int:
        return hash(self.id)

    def _p(self, template: str, **parts: Any) -> str:
        return self.client._path(template, id=self.id, **parts)

    def refresh(self) -> Dict[str, Any]:
        """Fetch the run's document (state, outcome, progress, attempts, ...) into `info`."""
        self.info = self.client._json("GET", self._p(wire.RUN))
        return self.info

    @property
    def state(self) -> str:
        """The current state (`queued`, `running`, `succeeded`, `failed`, `cancelled`), from
        the server."""
        return self.refresh()["state"]

    @property
    def outcome(self) -> Optional[Dict[str, Any]]:
        """Why the run ended (`{"reason": "completed"}`, `{"reason": "diverged", ...}`), or
        None while it has not; from the server."""
        return self.refresh().get("outcome")

    @property
    def name(self) -> Optional[str]:
        if "name" not in self.info:
            self.refresh()
        return self.info.get("name")

    def cancel(self) -> "Run":
        """Cancel the run (idempotent: a finished run is left as it is)."""
        self.info = self.client._json("POST", self._p(wire.RUN_CANCEL))
        return self

    def resume(self, or_start: bool = False) -> "Run":
        """Queue a cancelled or failed run again from its newest checkpoint (`ApiError` 409
        `not-resumable` or `no-checkpoint` otherwise); with `or_start`, a run that stored no
        checkpoint starts again from t = 0 instead of being refused."""
        path = self._p(wire.RUN_RESUME) + ("?from=checkpoint-or-start" if or_start else "")
        self.info = self.client._json("POST", path)
        return self

    def extend(self, t_end: float, *, idempotency_key: Optional[str] = None) -> "Run":
        """Continue this finished run to a later `t_end`, as a new run (returned) that resumes
        from its newest checkpoint before its end and takes the same steps: its outputs are
        those of the longer case run from t = 0 (docs/artifacts.md). `ApiError` 409
        `not-extendable` while the run is queued or running, `no-checkpoint` where it kept
        none before its end; 422 with every problem of the extended case."""
        headers = {"Content-Type": "application/json"}
        if idempotency_key is not None:
            headers[wire.IDEMPOTENCY_KEY] = _check_header_value(
                idempotency_key, "the Idempotency-Key"
            )
        body = dumps({"t_end": t_end}, "the extension")
        view = self.client._json("POST", self._p(wire.RUN_EXTEND), body=body, headers=headers)
        return Run(self.client, view["id"], view)

    # -- events -------------------------------------------------------------------------

    def events(
        self,
        after: int = 0,
        *,
        timeout: Optional[float] = None,
        reconnect_window: float = 60.0,
    ) -> Iterator[Event]:
        """The run's events after id `after` (0: from the first), then live ones as they
        happen, until the stream ends after the run's `end` event (a resumed run's log goes
        on after an earlier `end`: those events follow too).

        A broken connection (reset, a silent stream, a proxy's 502/503/504) is reconnected
        with `Last-Event-ID` set to the last event delivered, so every event is delivered once
        and in order. The first reconnect after a connection that delivered events is
        immediate, later ones back off from 0.1 s to 5 s; after `reconnect_window` seconds
        without a working connection it raises `ConnectionLost`. With `timeout` (seconds) it
        raises `TimeoutError` once that much time has passed (checked on every chunk the
        server sends, keep-alives included, and at least once a second). An error answer
        (404, 401, ...) raises `ApiError`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        last = int(after)
        if last < 0:
            raise ValueError("after must be a non-negative event id")
        path = self._p(wire.RUN_EVENTS)
        outage_since: Optional[float] = None
        delay = 0.0
        last_error: Optional[BaseException] = None
        while True:
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(f"run {self.id}: no end within {timeout} s")
            read_timeout = self.stream_read_timeout
            planned = False  # a short read timeout of our own, to look at the deadline
            if deadline is not None:
                tick = min(1.0, max(deadline - time.monotonic(), 0.001))
                if tick < read_timeout:
                    read_timeout, planned = tick, True
            headers = {"Accept": "text/event-stream", "Cache-Control": "no-store"}
            if last > 0:
                headers[wire.LAST_EVENT_ID] = str(last)
            ended = False  # the last event delivered is an `end`
            try:
                with self.client._http.stream(
                    "GET",
                    path,
                    headers=headers,
                    timeout=httpx.Timeout(self.client.timeout, read=read_timeout),
                ) as response:
                    if response.status_code >= 400:
                        response.read()
                        if response.status_code not in _RETRY_STATUSES:
                            raise ApiError.from_response(response)
                        raise _Retry(ApiError.from_response(response))
                    content_type = response.headers.get("content-type", "")
                    if not content_type.startswith("text/event-stream"):
                        raise ShearflowError(
                            f"run {self.id}: the event stream answered {content_type!r}"
                        )
                    outage_since = None
                    decoder = SseDecoder()
                    chunks = itertools.chain(response.iter_bytes(), [None])
                    for chunk in chunks:
                        # None: the stream ended; a line cut by it is dropped, never guessed.
                        items = decoder.feed(chunk) if chunk is not None else decoder.close()
                        for item in items:
                            if not isinstance(item, RawEvent):
                                continue
                            event = self._event(item)
                            if event.id <= last:
                                continue  # never twice, whatever the server sends
                            last = event.id
                            ended = event.is_end
                            delay = 0.0  # this connection worked: the next retry is at once
                            yield event
                        if deadline is not None and time.monotonic() >= deadline:
                            raise TimeoutError(f"run {self.id}: no end within {timeout} s")
            except httpx.TimeoutException as e:
                if deadline is not None and time.monotonic() >= deadline:
                    raise TimeoutError(f"run {self.id}: no end within {timeout} s") from e
                if planned and isinstance(e, httpx.ReadTimeout):
                    continue  # our own tick: look at the deadline, then go on
                last_error = e
            except httpx.TransportError as e:
                last_error = e
            except _Retry as e:
                last_error = e.error
            else:
                # The server closes the stream after an `end` with nothing after it, and at
                # once when asked for events after the newest `end`.
                if ended:
                    return
                try:
                    if self.refresh()["state"] in wire.TERMINAL_STATES:
                        return
                    last_error = ShearflowError("the stream ended before the run did")
                except httpx.TransportError as e:
                    last_error = e
            now = time.monotonic()
            if outage_since is None:
                outage_since = now
            elif now - outage_since > reconnect_window:
                raise ConnectionLost(
                    f"run {self.id}: the event stream broke and did not come back within "
                    f"{reconnect_window} s (last event {last}): {last_error}",
                    last,
                ) from last_error
            pause = delay
            if deadline is not None:
                pause = min(pause, max(deadline - now, 0.0))
            if pause > 0:
                time.sleep(pause)
            delay = min(max(delay * 2, 0.1), 5.0)

    def _event(self, raw: RawEvent) -> Event:
        try:
            seq = int(raw.id) if raw.id is not None else None
        except ValueError:
            seq = None
        if seq is None:
            raise ShearflowError(f"run {self.id}: an event without a numeric id: {raw!r}")
        try:
            data = json.loads(raw.data) if raw.data else None
        except ValueError as e:
            raise ShearflowError(f"run {self.id}: event {seq} has data that is not JSON") from e
        return Event(seq, raw.event, data)

    def progress(self, after: int = 0, **kwargs: Any) -> Iterator[Dict[str, Any]]:
        """The `progress` samples of `events()` (each a dict with `t`, `step`,
        `wall_shear_stress`, `n1`, `max_divergence`, `min_eig_b`, and the particle columns
        with a particle), until the run ends."""
        for event in self.events(after, **kwargs):
            if event.kind == "progress":
                yield event.data

    def wait(self, timeout: Optional[float] = None) -> "Run":
        """Block until the run is in a terminal state (`succeeded`, `failed`, `cancelled`) and
        return it; `TimeoutError` after `timeout` seconds. It does not raise for a failed run:
        look at `state` and `outcome`."""
        if self.refresh()["state"] in wire.TERMINAL_STATES:
            return self
        for _ in self.events(timeout=timeout):
            pass
        self.refresh()
        return self

    # -- outputs ------------------------------------------------------------------------

    def artifacts(self) -> List[Dict[str, Any]]:
        """Every artifact (outputs and checkpoints): `name`, `kind`, `bytes`, `blake3`,
        `attempt`, `href`, and `step`, `t` for a checkpoint."""
        return self.client._json("GET", self._p(wire.RUN_ARTIFACTS))["artifacts"]

    def provenance(self) -> Dict[str, Any]:
        """`GET /v1/runs/{id}/provenance`: the case, every attempt, the outputs' hashes."""
        return self.client._json("GET", self._p(wire.RUN_PROVENANCE))

    def text(self, name: str) -> str:
        """An artifact's content as text (`series.csv`, `particles.csv`, `provenance.json`)."""
        if not _safe_file_name(name):
            raise ValueError(f"{name!r} is not an artifact name")
        return self.client.request("GET", self._p(wire.RUN_ARTIFACT, name=name)).text

    def download(self, name: str, dir: Union[str, "os.PathLike[str]"] = ".") -> Path:
        """Download the artifact `name` into the directory `dir` (made if missing) and return
        the file's path. It is streamed to `dir/.NAME.part`, checked against the size the
        server declared and against its BLAKE3 hash (the ETag) when the `blake3` package is
        installed, and only then renamed to `dir/NAME`; a mismatch raises `IntegrityError`
        and leaves no file."""
        if not _safe_file_name(name):
            raise ValueError(f"{name!r} is not an artifact name (one plain file name)")
        directory = Path(dir)
        directory.mkdir(parents=True, exist_ok=True)
        target = directory / name
        partial = directory / f".{name}.part"
        try:
            import blake3 as _blake3
        except ImportError:
            _blake3 = None
        hasher = _blake3.blake3() if _blake3 is not None else None
        url = self._p(wire.RUN_ARTIFACT, name=name)
        with self.client._http.stream("GET", url) as response:
            if response.status_code >= 400:
                response.read()
                raise ApiError.from_response(response)
            declared = response.headers.get("content-length")
            etag = response.headers.get("etag", "").strip('"')
            size = 0
            try:
                with open(partial, "wb") as f:
                    for chunk in response.iter_bytes():
                        f.write(chunk)
                        size += len(chunk)
                        if hasher is not None:
                            hasher.update(chunk)
                if declared is not None and int(declared) != size:
                    raise IntegrityError(
                        f"{name}: {size} bytes arrived, the server declared {declared}"
                    )
                if hasher is not None and etag.startswith("blake3:"):
                    got = "blake3:" + hasher.hexdigest()
                    if got != etag:
                        raise IntegrityError(f"{name}: the download hashes to {got}, not {etag}")
                os.replace(partial, target)
            finally:
                if partial.exists():
                    partial.unlink()
        return target

    def table(self, name: str, pandas: Optional[bool] = None) -> Any:
        """A CSV artifact as a table: a pandas DataFrame when pandas is installed (or
        `pandas=True`), otherwise (or with `pandas=False`) a dict of columns `{header: [value
        per row]}` with numbers parsed (int where a cell is an integer, float otherwise)."""
        return table(self.text(name), pandas)

    def series(self, pandas: Optional[bool] = None) -> Any:
        """`series.csv` (one row per sample: `t, step, wall_shear_stress, n1,
        max_divergence, min_eig_b`, and `mean_abs_yp, mean_abs_px, mean_abs_py,
        mean_abs_pz` with a particle) as `table()` gives it."""
        return self.table("series.csv", pandas)


class _Retry(Exception):
    def __init__(self, error: ApiError) -> None:
        self.error = error
