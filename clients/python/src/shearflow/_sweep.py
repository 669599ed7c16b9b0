"""`Sweep`: a base case varied over a grid of parameters, every member an ordinary run.

Written against the endpoints of issue 16 §1; every path and field name is in `_wire`.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Union

import httpx

from . import _wire as wire
from ._errors import ShearflowError
from ._tables import table

if TYPE_CHECKING:
    from ._client import Client, Run

F = wire.SweepFields


def _sweep_id(raw: Any) -> Union[int, str]:
    if isinstance(raw, int) and not isinstance(raw, bool):
        return raw
    if isinstance(raw, str) and raw.isdigit():
        return int(raw)
    if isinstance(raw, str) and raw:
        return raw
    raise ShearflowError(f"the server named a sweep {raw!r}")


class Sweep:
    """A sweep on the server. `id` is its id; `info` is its document as last fetched
    (`refresh()`): counts by state and the members with their parameters."""

    def __init__(self, client: "Client", sweep_id: Union[int, str], info: Optional[Dict[str, Any]] = None):
        self.client = client
        self.id = _sweep_id(sweep_id)
        self.info: Dict[str, Any] = info or {}

    @classmethod
    def _from_created(cls, client: "Client", response: httpx.Response) -> "Sweep":
        """The sweep of a 202 answer to POST /v1/sweeps: its id from the body, or else from
        the last segment of `Location`."""
        body: Any = None
        if response.content:
            try:
                body = response.json()
            except ValueError:
                body = None
        raw = body.get(F.ID) if isinstance(body, dict) else None
        if raw is None:
            location = response.headers.get("location", "")
            raw = location.rstrip("/").rsplit("/", 1)[-1] if location else None
        if raw is None:
            raise ShearflowError("the server created a sweep but named neither id nor Location")
        info = body if isinstance(body, dict) and F.MEMBERS in body else None
        return cls(client, raw, info)

    def __repr__(self) -> str:
        return f"<Sweep {self.id}>"

    def _p(self, template: str) -> str:
        return self.client._path(template, id=self.id)

    def refresh(self) -> Dict[str, Any]:
        """Fetch the sweep's document into `info`."""
        self.info = self.client._json("GET", self._p(wire.SWEEP))
        return self.info

    def counts(self) -> Dict[str, int]:
        """Members by state (`{"queued": 3, "running": 1, "succeeded": 2, ...}`), from the
        server."""
        return dict(self.refresh().get(F.COUNTS) or {})

    def members(self) -> List[Dict[str, Any]]:
        """Every member as the server lists it (its run id, its parameters, its state), from
        the server."""
        return list(self.refresh().get(F.MEMBERS) or [])

    def runs(self) -> List["Run"]:
        """Every member as a `Run`, with `Run.parameters` set to its values of the sweep's
        pointers (`{"/fluid/de": 1.5, "/numerics/cells": 64}`)."""
        from ._client import Run

        out = []
        for member in self.members():
            run = Run(self.client, int(member[F.MEMBER_RUN]))
            run.parameters = member.get(F.MEMBER_PARAMETERS)
            out.append(run)
        return out

    def done(self) -> bool:
        """Whether no member is queued or running (from the server)."""
        info = self.refresh()
        counts = info.get(F.COUNTS)
        if isinstance(counts, dict):
            return sum(int(counts.get(s, 0)) for s in wire.ACTIVE_STATES) == 0
        members = info.get(F.MEMBERS) or []
        return all(m.get(F.MEMBER_STATE) in wire.TERMINAL_STATES for m in members)

    def wait(self, timeout: Optional[float] = None, *, poll: float = 2.0) -> "Sweep":
        """Block until no member is queued or running, asking the server every 0.1 s at
        first, backing off to every `poll` seconds; `TimeoutError` after `timeout` seconds.
        A failed member does not raise: see `counts()` and `summary()`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = 0.1
        while not self.done():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                raise TimeoutError(f"sweep {self.id}: members still active after {timeout} s")
            pause = delay if deadline is None else min(delay, deadline - now)
            time.sleep(max(pause, 0.0))
            delay = min(delay * 2, poll)
        return self

    def _action(self, template: str) -> "Sweep":
        response = self.client.request("POST", self._p(template))
        if response.content:
            try:
                body = response.json()
            except ValueError:
                body = None
            if isinstance(body, dict) and F.MEMBERS in body:
                self.info = body
        return self

    def cancel(self) -> "Sweep":
        """Cancel every member that has not ended."""
        return self._action(wire.SWEEP_CANCEL)

    def resume(self) -> "Sweep":
        """Resume every cancelled or failed member from its newest checkpoint."""
        return self._action(wire.SWEEP_RESUME)

    def retry_failed(self) -> "Sweep":
        """Queue every failed member again."""
        return self._action(wire.SWEEP_RETRY_FAILED)

    def summary(self, pandas: Optional[bool] = None) -> Any:
        """`summary.csv` (one row per member: its parameters, state, wall time and terminal
        metrics) as a pandas DataFrame when pandas is installed (or `pandas=True`), otherwise
        (or `pandas=False`) a dict of columns `{header: [value per row]}`."""
        return table(self.client.request("GET", self._p(wire.SWEEP_SUMMARY)).text, pandas)
