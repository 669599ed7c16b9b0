#!/usr/bin/env python3
"""Load client for a running shearflow service (issue 4, "Load").

N submissions (POST /v1/runs) from C concurrent clients while S SSE subscribers each follow
one of the submitted runs (GET /v1/runs/{id}/events, no Last-Event-ID, so from event 1)
until its `end` event. Afterwards every followed run's log is replayed in full and compared
with what the live subscriber received: same ids, kinds and data, ids 1..n with no gap or
repeat, `end` last.

Measured: submit latency (p50, p99, max; from sending the request to having read the whole
202 body), SSE connect latency (to the response headers), errors (any non-2xx answer, any
connection or protocol error, any stream that ends without `end`), SSE completeness, the
time for the queue to drain, and the server's own counters from /metrics.

Everything is bounded: a fixed number of requests and a global deadline (--deadline); at the
deadline every open stream is abandoned and counted as incomplete. Only aiohttp is needed
(bench/load/run.sh installs it into a venv). The URL must be on 127.0.0.1 / localhost.
"""

import argparse
import asyncio
import json
import math
import os
import platform
import re
import sys
import time
import urllib.parse

import aiohttp


def case_json(i: int, args) -> str:
    """A tiny fluid-only case; the name makes each request distinct."""
    return json.dumps(
        {
            "name": f"load-{i}",
            "domain": {"lx": args.lx, "ly": 1.0, "lz": args.lx},
            "flow": {"re": 0.5},
            "fluid": {"model": "newtonian"},
            "numerics": {"cells": args.cells},
            "run": {"t_end": args.t_end, "sample_every": args.sample_every},
        }
    )


def pct(xs, p):
    """Nearest-rank percentile (p in 0..100) of a non-empty list."""
    s = sorted(xs)
    k = max(0, min(len(s) - 1, math.ceil(p / 100.0 * len(s)) - 1))
    return s[k]


class SseError(Exception):
    pass


async def read_sse(resp, deadline):
    """Reads a whole event stream: returns [(id, event, data)] and whether it ended with
    `end` followed by the close of the stream."""
    events = []
    cur = {"id": None, "event": "message", "data": []}
    saw_end = False
    buf = b""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise SseError("deadline while reading the stream")
        try:
            chunk = await asyncio.wait_for(resp.content.readany(), timeout=left)
        except asyncio.TimeoutError:
            raise SseError("deadline while reading the stream")
        if not chunk:
            break
        buf += chunk
        while True:
            # SSE lines end in \n, \r\n or \r; the server writes \n.
            nl = buf.find(b"\n")
            if nl < 0:
                break
            line = buf[:nl].rstrip(b"\r").decode("utf-8")
            buf = buf[nl + 1 :]
            if line == "":
                if cur["data"] or cur["id"] is not None:
                    ev = (cur["id"], cur["event"], "\n".join(cur["data"]))
                    if saw_end:
                        raise SseError(f"event after `end`: {ev[:2]}")
                    events.append(ev)
                    if ev[1] == "end":
                        saw_end = True
                cur = {"id": None, "event": "message", "data": []}
                continue
            if line.startswith(":"):
                continue  # comment (keep-alive)
            field, _, value = line.partition(":")
            if value.startswith(" "):
                value = value[1:]
            if field == "id":
                cur["id"] = value
            elif field == "event":
                cur["event"] = value
            elif field == "data":
                cur["data"].append(value)
            elif field == "retry":
                pass
            else:
                raise SseError(f"unknown SSE field {field!r}")
    return events, saw_end


def check_ids(events):
    """Problems with the ids of a complete stream read from the start (empty when fine)."""
    problems = []
    try:
        ids = [int(e[0]) for e in events]
    except (TypeError, ValueError):
        return [f"non-integer id in {[e[0] for e in events][:5]}"]
    if not ids:
        return ["no events"]
    if ids[0] != 1:
        problems.append(f"first id {ids[0]}, not 1")
    for a, b in zip(ids, ids[1:]):
        if b == a:
            problems.append(f"repeat of id {a}")
        elif b != a + 1:
            problems.append(f"gap {a} -> {b}")
    if events[-1][1] != "end":
        problems.append(f"last event is {events[-1][1]!r}, not end")
    return problems


class Stats:
    def __init__(self):
        self.submit_lat = []
        self.submit_err = []  # (index, what)
        self.sse_connect_lat = []
        self.sse_err = []  # (run id, what)
        self.sse_ok = 0
        self.sse_incomplete = []  # (run id, problems)
        self.open_streams = 0
        self.peak_streams = 0
        self.live = {}  # run id -> events
        self.outcomes = {}  # run id -> end data
        self.submit_t0 = None
        self.submit_t1 = None
        self.last_end = None


async def follow(sub_session, url, run_id, stats, deadline):
    t0 = time.perf_counter()
    try:
        async with sub_session.get(
            f"{url}/v1/runs/{run_id}/events",
            headers={"accept": "text/event-stream"},
            timeout=aiohttp.ClientTimeout(
                total=max(1.0, deadline - time.monotonic()), sock_connect=10
            ),
        ) as resp:
            stats.sse_connect_lat.append(time.perf_counter() - t0)
            if resp.status != 200:
                body = (await resp.text())[:200]
                stats.sse_err.append((run_id, f"HTTP {resp.status}: {body}"))
                return
            ctype = resp.headers.get("content-type", "")
            if not ctype.startswith("text/event-stream"):
                stats.sse_err.append((run_id, f"content-type {ctype!r}"))
                return
            stats.open_streams += 1
            stats.peak_streams = max(stats.peak_streams, stats.open_streams)
            try:
                events, saw_end = await read_sse(resp, deadline)
            finally:
                stats.open_streams -= 1
    except SseError as e:
        stats.sse_err.append((run_id, str(e)))
        return
    except (aiohttp.ClientError, asyncio.TimeoutError, OSError) as e:
        stats.sse_err.append((run_id, f"{type(e).__name__}: {e}"))
        return
    stats.live[run_id] = events
    stats.last_end = time.monotonic()
    if not saw_end:
        stats.sse_err.append((run_id, "stream closed without an `end` event"))
        return
    stats.outcomes[run_id] = events[-1][2]


async def submitter(session, url, counter, args, stats, follow_tasks, sub_session, deadline):
    while True:
        i = counter[0]
        if i >= args.submissions:
            return
        counter[0] += 1
        body = case_json(i, args)
        t0 = time.perf_counter()
        try:
            async with session.post(
                f"{url}/v1/runs",
                data=body,
                headers={"content-type": "application/json"},
            ) as resp:
                text = await resp.text()
                dt = time.perf_counter() - t0
                if resp.status // 100 != 2:
                    stats.submit_err.append((i, f"HTTP {resp.status}: {text[:200]}"))
                    continue
                stats.submit_lat.append(dt)
                run = json.loads(text)
        except (aiohttp.ClientError, asyncio.TimeoutError, OSError, ValueError) as e:
            stats.submit_err.append((i, f"{type(e).__name__}: {e}"))
            continue
        if i % args.follow_every == 0 and len(follow_tasks) < args.subscribers:
            follow_tasks.append(
                asyncio.ensure_future(follow(sub_session, url, run["id"], stats, deadline))
            )


async def scrape_metrics(session, url):
    async with session.get(f"{url}/metrics") as resp:
        text = await resp.text()
        if resp.status != 200:
            raise RuntimeError(f"/metrics: HTTP {resp.status}")
    out = {}
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, _, value = line.rpartition(" ")
        out[name] = float(value)
    return out


async def replay_all(session, url, stats, deadline):
    """Full replay of every followed run, compared with the live stream."""
    mismatches = []
    errors = []
    sem = asyncio.Semaphore(20)

    async def one(run_id, live):
        async with sem:
            try:
                async with session.get(f"{url}/v1/runs/{run_id}/events") as resp:
                    if resp.status != 200:
                        errors.append((run_id, f"replay HTTP {resp.status}"))
                        return
                    events, saw_end = await read_sse(resp, deadline)
            except (SseError, aiohttp.ClientError, asyncio.TimeoutError, OSError) as e:
                errors.append((run_id, f"replay {type(e).__name__}: {e}"))
                return
        problems = check_ids(live)
        if not saw_end:
            problems.append("replay without end")
        if events != live:
            problems.append(
                f"live stream ({len(live)} events, ids {live[0][0] if live else None}.."
                f"{live[-1][0] if live else None}) differs from the replay ({len(events)} events)"
            )
        if problems:
            mismatches.append((run_id, problems))

    await asyncio.gather(*(one(r, ev) for r, ev in stats.live.items()))
    return mismatches, errors


def summary_ms(xs):
    if not xs:
        return None
    return {
        "n": len(xs),
        "p50_ms": round(pct(xs, 50) * 1e3, 2),
        "p90_ms": round(pct(xs, 90) * 1e3, 2),
        "p99_ms": round(pct(xs, 99) * 1e3, 2),
        "max_ms": round(max(xs) * 1e3, 2),
        "mean_ms": round(sum(xs) / len(xs) * 1e3, 2),
    }


async def main_async(args):
    url = args.url.rstrip("/")
    host = urllib.parse.urlparse(url).hostname
    if host not in ("127.0.0.1", "localhost", "::1"):
        sys.exit(f"load.py: refusing to load {host!r}: loopback only")
    start = time.monotonic()
    deadline = start + args.deadline
    stats = Stats()
    timeout = aiohttp.ClientTimeout(total=None, sock_connect=10)
    req_timeout = aiohttp.ClientTimeout(total=30, sock_connect=10)

    # One connection per submitting client (keep-alive), as 50 separate clients would have.
    sessions = [
        aiohttp.ClientSession(
            connector=aiohttp.TCPConnector(limit=1, force_close=False), timeout=req_timeout
        )
        for _ in range(args.clients)
    ]
    sub_session = aiohttp.ClientSession(
        connector=aiohttp.TCPConnector(limit=0), timeout=timeout
    )
    misc = aiohttp.ClientSession(timeout=req_timeout)
    try:
        # The server answers before we start.
        async with misc.get(f"{url}/healthz") as resp:
            if resp.status != 200:
                sys.exit(f"load.py: /healthz answered {resp.status}")
        before = await scrape_metrics(misc, url)

        counter = [0]
        follow_tasks = []
        stats.submit_t0 = time.monotonic()
        await asyncio.gather(
            *(
                submitter(s, url, counter, args, stats, follow_tasks, sub_session, deadline)
                for s in sessions
            )
        )
        stats.submit_t1 = time.monotonic()
        submitted = len(stats.submit_lat)
        print(
            f"load.py: {submitted} submitted in {stats.submit_t1 - stats.submit_t0:.2f} s, "
            f"{len(stats.submit_err)} errors; {len(follow_tasks)} subscribers following",
            file=sys.stderr,
        )

        # Wait for the subscribers (each ends at its run's `end` event or at the deadline).
        last_report = time.monotonic()
        pending = set(follow_tasks)
        while pending:
            done, pending = await asyncio.wait(pending, timeout=5)
            if time.monotonic() - last_report > 10:
                last_report = time.monotonic()
                print(
                    f"load.py: {len(follow_tasks) - len(pending)}/{len(follow_tasks)} "
                    f"subscribers done, {stats.open_streams} streams open",
                    file=sys.stderr,
                )
        t_followed = time.monotonic()

        # Then for the whole queue to drain (bounded by the deadline).
        drained = None
        m = {}
        while time.monotonic() < deadline:
            m = await scrape_metrics(misc, url)
            active = m.get('shearflow_runs{state="queued"}', 0) + m.get(
                'shearflow_runs{state="running"}', 0
            )
            if active == 0:
                drained = time.monotonic()
                break
            await asyncio.sleep(0.5)

        mismatches, replay_errors = await replay_all(misc, url, stats, deadline + 30)
        after = await scrape_metrics(misc, url)
    finally:
        for s in sessions:
            await s.close()
        await sub_session.close()
        await misc.close()

    outcomes = {}
    for data in stats.outcomes.values():
        try:
            d = json.loads(data)
            key = f"{d.get('state')}/{json.dumps(d.get('outcome'), sort_keys=True)}"
        except ValueError:
            key = "unparsable"
        outcomes[key] = outcomes.get(key, 0) + 1

    def delta(name):
        return after.get(name, 0) - before.get(name, 0)

    server_submit = None
    k_cnt = 'shearflow_http_requests_total{method="POST",route="/v1/runs",status="202"}'
    k_sum = 'shearflow_http_request_duration_seconds_sum{method="POST",route="/v1/runs",status="202"}'
    if delta(k_cnt) > 0:
        server_submit = round(delta(k_sum) / delta(k_cnt) * 1e3, 3)
    non2xx = {
        k: v
        for k, v in after.items()
        if k.startswith("shearflow_http_requests_total")
        and not re.search(r'status="[23]\d\d"', k)
        and v - before.get(k, 0) > 0
    }
    complete = len(
        [
            r
            for r in stats.live
            if r in stats.outcomes
            and r not in {x for x, _ in mismatches}
            and r not in {x for x, _ in replay_errors}
        ]
    )
    errors = len(stats.submit_err) + len(stats.sse_err) + len(replay_errors)
    result = {
        "url": url,
        "host": platform.node(),
        "submissions": args.submissions,
        "clients": args.clients,
        "subscribers": len(follow_tasks),
        "case": json.loads(case_json(0, args)),
        "submit": summary_ms(stats.submit_lat),
        "submit_wall_s": round(stats.submit_t1 - stats.submit_t0, 3),
        "submit_rate_per_s": round(len(stats.submit_lat) / (stats.submit_t1 - stats.submit_t0), 1),
        "server_mean_submit_ms": server_submit,
        "sse_connect": summary_ms(stats.sse_connect_lat),
        "peak_open_streams_client": stats.peak_streams,
        "followed_runs_ended_after_s": round((stats.last_end or t_followed) - stats.submit_t0, 2),
        "queue_drained_after_s": round(drained - stats.submit_t0, 2) if drained else None,
        "errors": {
            "total": errors,
            "submit": len(stats.submit_err),
            "sse": len(stats.sse_err),
            "replay": len(replay_errors),
            "examples": (stats.submit_err + stats.sse_err + replay_errors)[:10],
        },
        "sse_complete": complete,
        "sse_incomplete": len(follow_tasks) - complete,
        "sse_mismatches": mismatches[:10],
        "events_per_followed_run": summary_counts([len(e) for e in stats.live.values()]),
        "followed_outcomes": outcomes,
        "runs_by_state_at_end": {
            k.split('"')[1]: int(v) for k, v in after.items() if k.startswith("shearflow_runs{")
        },
        "server": {
            "leases_granted": delta("shearflow_leases_granted_total"),
            "leases_expired": delta("shearflow_leases_expired_total"),
            "stale_lease_writes": delta("shearflow_stale_lease_writes_total"),
            "progress_samples": delta("shearflow_progress_samples_total"),
            "non_2xx_3xx_responses": non2xx,
        },
        "target": {
            "zero_errors": errors == 0,
            "p99_submit_under_50ms": bool(stats.submit_lat) and pct(stats.submit_lat, 99) < 0.050,
            "every_subscriber_every_event": complete == args.subscribers,
        },
        "elapsed_s": round(time.monotonic() - start, 2),
    }
    result["target"]["met"] = all(result["target"].values())
    return result


def summary_counts(xs):
    if not xs:
        return None
    return {"min": min(xs), "max": max(xs), "total": sum(xs)}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", required=True)
    p.add_argument("--submissions", type=int, default=1000)
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--subscribers", type=int, default=200)
    p.add_argument("--deadline", type=float, default=600.0, help="seconds for the whole load")
    p.add_argument("--cells", type=int, default=8)
    p.add_argument("--lx", type=float, default=0.5)
    p.add_argument("--t-end", type=float, default=0.05)
    p.add_argument("--sample-every", type=float, default=0.01)
    p.add_argument("--json", help="write the result here as JSON")
    args = p.parse_args()
    if not (0 < args.subscribers <= args.submissions and args.clients > 0):
        p.error("need 0 < subscribers <= submissions and clients > 0")
    if not (args.submissions <= 100_000 and args.deadline <= 3600):
        p.error("bounded loads only: at most 100000 submissions and a 3600 s deadline")
    # Follow every k-th submission, spread over the whole submit phase.
    args.follow_every = max(1, args.submissions // args.subscribers)
    result = asyncio.run(main_async(args))
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0 if result["target"]["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
