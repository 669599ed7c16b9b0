"""Exceptions: every error answer of the server becomes an `ApiError` carrying its
problem+json document (RFC 9457), with every field problem listed."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Dict, List, Optional

import httpx

PROBLEM_JSON = "application/problem+json"


class ShearflowError(Exception):
    """Base class of the client's own errors."""


@dataclass(frozen=True)
class Problem:
    """One problem of an error answer: where (a JSON pointer into the request body, `""` for
    the whole of it) and what."""

    pointer: str
    message: str

    def __str__(self) -> str:
        return f"{self.pointer or '(body)'}: {self.message}"


class ApiError(ShearflowError):
    """The server answered with an error status.

    Attributes: `status` (the HTTP status), `type` (the problem type, e.g.
    `/problems/invalid-case`), `title`, `detail`, `problems` (every `Problem`, in the server's
    order), `body` (the whole problem document as a dict; `{}` when the answer was not
    problem+json), `method` and `url` of the request, and `headers` of the answer.
    """

    def __init__(
        self,
        status: int,
        type: str,
        title: str,
        detail: str,
        problems: List[Problem],
        body: Dict[str, Any],
        method: str = "",
        url: str = "",
        headers: Optional[httpx.Headers] = None,
    ) -> None:
        self.status = status
        self.type = type
        self.title = title
        self.detail = detail
        self.problems = problems
        self.body = body
        self.method = method
        self.url = url
        self.headers = headers if headers is not None else httpx.Headers()
        super().__init__(str(self))

    @property
    def kind(self) -> str:
        """The last segment of `type` (`invalid-case`, `not-found`, ...)."""
        return self.type.rsplit("/", 1)[-1]

    def __str__(self) -> str:
        head = f"{self.method} {self.url}: {self.status} {self.title}"
        if self.type:
            head += f" ({self.type})"
        if self.detail:
            head += f": {self.detail}"
        return "\n".join([head] + [f"  {p}" for p in self.problems])

    @classmethod
    def from_response(cls, response: httpx.Response) -> "ApiError":
        """The error of an answer with a 4xx or 5xx status (its body must have been read)."""
        request = response.request
        method, url = request.method, str(request.url)
        content_type = response.headers.get("content-type", "")
        essence = content_type.split(";", 1)[0].strip().lower()
        text = response.text
        body: Dict[str, Any] = {}
        if essence in (PROBLEM_JSON, "application/json"):
            try:
                parsed = json.loads(text)
            except ValueError:
                parsed = None
            if isinstance(parsed, dict):
                body = parsed
        problems = []
        for p in body.get("problems") or []:
            if isinstance(p, dict):
                problems.append(Problem(str(p.get("pointer", "")), str(p.get("message", ""))))
        if body:
            detail = str(body.get("detail", ""))
        else:
            # Not a problem document (a proxy's page, an empty body): keep a bounded excerpt.
            detail = text.strip()[:500]
        return cls(
            status=response.status_code,
            type=str(body.get("type", "")),
            title=str(body.get("title", response.reason_phrase or "")),
            detail=detail,
            problems=problems,
            body=body,
            method=method,
            url=url,
            headers=response.headers,
        )


class ConnectionLost(ShearflowError):
    """An event stream could not be re-established within the reconnect window.

    `last_event_id` is the id of the last event delivered (0 if none): pass it as `after=`
    to `Run.events()` to go on from there."""

    def __init__(self, message: str, last_event_id: int) -> None:
        self.last_event_id = last_event_id
        super().__init__(message)


class IntegrityError(ShearflowError):
    """A downloaded artifact does not match the size or hash the server listed for it
    (nothing was written in its place)."""
