#!/usr/bin/env python3
"""The fault campaign (issue 19 §2): break the service on purpose and check that nothing is lost.

    python3 bench/faults/faults.py BINARY worker-kill N      # N SIGKILLs of workers mid-run
    python3 bench/faults/faults.py BINARY server-kill N      # N SIGKILLs of the server under load
    python3 bench/faults/faults.py BINARY disk-full          # the data directory fills up (needs root: a tmpfs)
    python3 bench/faults/faults.py BINARY clock-skew N       # N takeovers between workers at +-30 s (libfaketime)
    python3 bench/faults/faults.py BINARY net-cut N          # N workers cut off and reconnected (root: ip netns)
    python3 bench/faults/faults.py BINARY sse-hold [N [S]]   # N SSE subscribers (1000) held S seconds (600)
    python3 bench/faults/faults.py BINARY queue-10k [N]      # latencies with N (10 000) queued runs
    python3 bench/faults/faults.py BINARY soak [MIN]         # MIN (30) minutes at one submission a second

Standard library only. Each kind starts its own `shearflow up` on a free port with a fresh
data directory, prints one line per trial (or sample) and a summary, and exits non-zero when
any trial lost or changed something. `.ci/faults.sh` runs a short version; docs/reliability.md
has the long runs' results. FAULTS_LOGS=DIR keeps the workers' logs of clock-skew and net-cut
under DIR.

- worker-kill: a reference run of a small case (Giesekus, 24 cells, a free spheroid,
  checkpoints every few dozen steps) runs uninterrupted; then each trial submits the same case,
  SIGKILLs its worker at a random time in the middle of the run (drawn from the seed, between
  10 % and 90 % of t_end; t_end = 4, lengthened to about 5 s of the machine's time when the
  reference runs in under 3 s), starts a new worker, and checks that the run succeeds with an
  attempt restored from a checkpoint and that its series.csv and particles.csv are
  byte-identical to the reference's.
- server-kill: 50 submitter threads each submit runs with their own Idempotency-Keys (a
  submission is acknowledged when the server answers 202 with an id); meanwhile the server is
  SIGKILLed at a random moment and restarted on the same port and data. A submitter whose
  request failed retries it with the same key until it is acknowledged. At the end every
  acknowledged submission must be stored with the id it was acknowledged with, and no key may
  have made two runs.
- disk-full: the data directory is a small tmpfs; a run's checkpoints fill it; the check is
  that submissions then fail with 507, that nothing stored earlier is lost, and that the run
  resumes and succeeds once space is freed. Then a second trial: the disk is full from before
  the run's first step to well past its end (every checkpoint and output refused), then freed;
  the run must succeed, byte-identical to the first, without anyone resuming it.
- clock-skew: the worker-kill case on a worker whose wall clock is off by +30 s (or -30 s,
  alternately; libfaketime, the monotonic clock left alone); it must keep its lease while it
  runs; it is then SIGSTOPped past the lease TTL, a worker skewed the other way takes the run
  over, and the first is continued: its late writes must be refused (409, counted by the
  server's /metrics), the run byte-identical, with two attempts and one restore.
- net-cut: the same case on a worker in a network namespace joined by a veth pair (the server
  bound to the host's end, with tokens); mid-run the link is cut (packets dropped silently)
  for 8 s, more than five lease TTLs, while a worker on the host takes the run over; then the
  link is restored. The cut worker's late writes must be refused with 409, the run
  byte-identical, and every output but the checkpoints written by the last attempt.
- sse-hold: one long run (cancelled at the end) on one worker, N subscribers of its event
  stream held for S seconds; each must have received exactly the run's stored log, in order,
  up to its `end`; the server's RSS and CPU are sampled.
- queue-10k: N runs queued and no worker; latencies of every page of `GET /v1/runs`, of
  `GET /v1/runs/{id}` at random ids and of `POST /v1/worker/lease` (the claim), each on one
  kept-alive connection, as p50/p99/max.
- soak: one 8-cell Newtonian run submitted a second for MIN minutes with one worker; the
  server's RSS every 10 s and the least-squares slope of it, over all samples and after the
  first 5 minutes (flat: within two standard errors of zero); every run must succeed.
"""

import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request

DEADLINE = 120.0


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A `shearflow up --workers 0` on a fixed port (so that a restart keeps the URL)."""

    def __init__(self, binary, data, port, lease_ttl=1.5, host="127.0.0.1"):
        self.binary, self.data, self.port, self.lease_ttl = binary, data, port, lease_ttl
        self.host = host
        self.url = f"http://{host}:{port}"
        self.proc = None
        self.start()

    def start(self):
        self.proc = subprocess.Popen(
            [self.binary, "up", "--workers", "0", "--bind", f"{self.host}:{self.port}",
             "--data", self.data, "--lease-ttl", str(self.lease_ttl)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=dict(os.environ, RUST_LOG="warn"))
        start = time.monotonic()
        while True:
            try:
                get(self.url + "/healthz")
                return
            except OSError:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"shearflow up exited with {self.proc.returncode}")
                if time.monotonic() - start > DEADLINE:
                    raise RuntimeError("shearflow up did not answer")
                time.sleep(0.05)

    def kill(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()


# Sent with every request when set (net-cut: a server bound beyond loopback needs tokens).
AUTH = {}


def request(method, url, body=None, headers=None, timeout=10.0):
    data = None if body is None else body.encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={**AUTH, **(headers or {})})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return r.status, r.read()


def get(url):
    return request("GET", url)[1]


def get_json(url):
    return json.loads(get(url))


def submit(url, case, key=None):
    headers = {"Content-Type": "application/json"}
    if key:
        headers["Idempotency-Key"] = key
    status, body = request("POST", url + "/v1/runs", case, headers)
    assert status == 202, status
    return json.loads(body)["id"]


def wait_run(url, run_id, done=lambda r: r["state"] in ("succeeded", "failed", "cancelled")):
    start = time.monotonic()
    while True:
        run = get_json(f"{url}/v1/runs/{run_id}")
        if done(run):
            return run
        if time.monotonic() - start > DEADLINE:
            raise RuntimeError(f"run {run_id} stuck: {run}")
        time.sleep(0.02)


def artifact(url, run_id, name):
    listing = get_json(f"{url}/v1/runs/{run_id}/artifacts")
    for a in listing["artifacts"]:
        if a["name"] == name:
            return get(url + a["href"])
    raise KeyError(f"run {run_id} has no {name}")


def worker(binary, url):
    return subprocess.Popen([binary, "worker", "--server", url],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL,
                            env=dict(os.environ, RUST_LOG="warn", RAYON_NUM_THREADS="1"))


def kill_case(name, t_end=4.0):
    """A run of several seconds with a checkpoint every 0.25 time units (~60 steps): Giesekus,
    24 cells, a free spheroid (b = 3 h) off the mid-plane."""
    return json.dumps({
        "name": name,
        "flow": {"re": 0.5},
        "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091},
        "numerics": {"cells": 24},
        "run": {"t_end": t_end, "sample_every": 0.05, "checkpoint_every": 0.25},
        "particles": [{"a": 0.25, "b": 0.125, "position": [0.5, 0.1, 0.5],
                       "orientation": [0.0, 0.31, 0.95], "motion": "free"}],
    })


def worker_kill(binary, trials, seed):
    rng = random.Random(seed)
    data = tempfile.mkdtemp(prefix="faults-")
    server = Server(binary, data, free_port())
    failures = 0
    try:
        # a quiet machine ran t_end = 4 in 0.9 s, and a kill drawn late in the run came after
        # its end: the run is made long enough for about 5 s of this machine's time
        t_end = 4.0
        for _ in range(2):
            case = kill_case("worker-kill", t_end)
            ref_id = submit(server.url, case, f"reference-{t_end:g}")
            w = worker(binary, server.url)
            t0 = time.monotonic()
            ref = wait_run(server.url, ref_id)
            took = time.monotonic() - t0
            print(f"worker-kill: the reference run to t = {t_end:g} took {took:.1f} s", flush=True)
            w.kill()
            w.wait()
            assert ref["state"] == "succeeded", ref
            if took >= 3.0:
                break
            t_end = min(40.0, round(t_end * 5.0 / max(took, 0.1)))
        want = {n: artifact(server.url, ref_id, n) for n in ("series.csv", "particles.csv")}
        for trial in range(trials):
            at = rng.uniform(0.1, 0.9) * t_end
            run_id = submit(server.url, case, f"trial-{trial}")
            w = worker(binary, server.url)
            wait_run(server.url, run_id,
                     lambda r: (r.get("progress") or {}).get("t", 0.0) >= at
                     or r["state"] == "succeeded")
            w.send_signal(signal.SIGKILL)
            w.wait()
            killed_at = (get_json(f"{server.url}/v1/runs/{run_id}").get("progress") or {}).get("t")
            w = worker(binary, server.url)
            run = wait_run(server.url, run_id)
            w.kill()
            w.wait()
            got = {n: artifact(server.url, run_id, n) for n in want}
            same = all(got[n] == want[n] for n in want)
            attempts = len(run.get("attempts", []))
            # the stored event log, as the stream replays it (it ends at the run's `end`)
            events = get(f"{server.url}/v1/runs/{run_id}/events").decode()
            restored = "event: restored" in events
            mid_run = killed_at is not None and killed_at < t_end
            ok = run["state"] == "succeeded" and same and attempts >= 2 and restored and mid_run
            failures += not ok
            print(f"worker-kill {trial}: killed at t = {killed_at} (drawn {at:.3f}); "
                  f"{run['state']}, {attempts} attempts, restored from a checkpoint: {restored}, "
                  f"byte-identical: {same}{'' if ok else '  <-- FAILED'}", flush=True)
    finally:
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
    print(f"worker-kill: {trials - failures}/{trials} byte-identical to the uninterrupted run")
    return failures


def tiny_case(name):
    return json.dumps({
        "name": name,
        "flow": {"re": 0.5},
        "fluid": {"model": "newtonian"},
        "numerics": {"cells": 8},
        "run": {"t_end": 0.1, "sample_every": 0.05},
    })


def server_kill(binary, kills, seed, submitters=50, per_submitter=2):
    rng = random.Random(seed)
    data = tempfile.mkdtemp(prefix="faults-")
    server = Server(binary, data, free_port())
    acked = {}  # key -> id
    started = set()
    lock = threading.Lock()
    retries = [0]
    errors = []
    failures = 0
    try:
        for k in range(kills):
            stop = threading.Event()

            def submitter(s):
                # submit until the server has been killed and is back, and a few more after
                i = 0
                while not stop.is_set() or i < per_submitter:
                    key = f"k{k}-s{s}-{i}"
                    i += 1
                    with lock:
                        started.add(key)
                    start = time.monotonic()
                    while True:
                        try:
                            run_id = submit(server.url, tiny_case(key), key)
                            break
                        except urllib.error.HTTPError as e:
                            if e.code < 500:
                                errors.append(f"{key}: {e.code} {e.read()[:200]!r}")
                                return
                        except OSError:
                            pass
                        # no answer (the server is down) or a 5xx: retry with the same key
                        with lock:
                            retries[0] += 1
                        if time.monotonic() - start > DEADLINE:
                            errors.append(f"{key}: no answer within {DEADLINE} s")
                            return
                        time.sleep(0.05)
                    with lock:
                        acked[key] = run_id

            threads = [threading.Thread(target=submitter, args=(s,)) for s in range(submitters)]
            retried_before = retries[0]
            for t in threads:
                t.start()
            time.sleep(rng.uniform(0.05, 0.4))
            server.kill()
            server.start()
            time.sleep(0.2)
            stop.set()
            for t in threads:
                t.join()
            in_flight = retries[0] - retried_before
            # every acknowledged key is stored once, under the id it was acknowledged with
            runs = []
            cursor = None
            while True:
                page = get_json(server.url + "/v1/runs?limit=100"
                                + (f"&cursor={cursor}" if cursor else ""))
                runs.extend(page["runs"])
                cursor = page.get("next_cursor")
                if not cursor:
                    break
            by_name = {}
            for r in runs:
                by_name.setdefault(r["name"], []).append(r["id"])
            dup = [n for n, ids in by_name.items() if len(ids) > 1]
            lost = [key for key, rid in acked.items() if by_name.get(key) != [rid]]
            unacked = started - set(acked)
            ok = not dup and not lost and not errors and not unacked and in_flight > 0
            failures += not ok
            if errors:
                print(f"server-kill {k}: submitters failed: {errors[:3]}", flush=True)
            print(f"server-kill {k}: {len(acked)} acknowledged so far, {len(runs)} stored, "
                  f"{in_flight} requests retried across this kill, lost {len(lost)}, "
                  f"duplicated {len(dup)}, never acknowledged {len(unacked)}"
                  f"{'' if ok else '  <-- FAILED ' + repr((lost[:3], dup[:3]))}", flush=True)
    finally:
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
    print(f"server-kill: {kills - failures}/{kills} kills with no acknowledged submission lost "
          f"or duplicated ({len(acked)} submissions, {retries[0]} retried requests)")
    return failures


def disk_full(binary, seed):
    if os.geteuid() != 0:
        print("disk-full: needs root (a tmpfs mount); not run")
        return 0
    mount = tempfile.mkdtemp(prefix="faults-tmpfs-")
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", mount], check=True)
    server = None
    failures = 0
    reference = None
    try:
        data = os.path.join(mount, "data")
        server = Server(binary, data, free_port())
        early = submit(server.url, tiny_case("before-the-disk-filled"), "early")
        w = worker(binary, server.url)
        wait_run(server.url, early)
        early_series = artifact(server.url, early, "series.csv")
        filler = os.path.join(mount, "filler")
        # a run in the middle of its work when the disk fills up completely
        run_id = submit(server.url, kill_case("disk-full"), "disk-full")
        wait_run(server.url, run_id, lambda r: (r.get("progress") or {}).get("t", 0) > 0.5)
        fill(filler)
        # A submission may still fit in space SQLite holds already (free pages, the WAL file's
        # room after a checkpoint): it is stored, 202. Submit until one needs new space; that
        # one must be a clear 507 (never a 500), and every one accepted before it must survive.
        accepted = []
        status = None
        for i in range(5000):
            try:
                answer = request("POST", server.url + "/v1/runs", tiny_case(f"while-full-{i}"),
                                 {"Content-Type": "application/json"})
                status = answer[0]
            except urllib.error.HTTPError as e:
                status = e.code
            if status != 202:
                break
            accepted.append(json.loads(answer[1])["id"])
        # let the run meet the full disk (its checkpoints, its final outputs), then free it
        time.sleep(8.0)  # the reference run takes ~3 s: long enough to meet the full disk
        full = get_json(f"{server.url}/v1/runs/{run_id}")
        state_when_full = full["state"]
        os.remove(filler)
        run = wait_run(server.url, run_id)
        resumed = None
        if run["state"] != "succeeded":
            try:
                resumed = request("POST", f"{server.url}/v1/runs/{run_id}/resume", "")[0]
            except urllib.error.HTTPError as e:
                resumed = f"{e.code} {e.read()[:160]!r}"
            if resumed == 202:
                run = wait_run(server.url, run_id)
        early_ok = artifact(server.url, early, "series.csv") == early_series
        kept = sum(1 for a in accepted if get_json(f"{server.url}/v1/runs/{a}")["id"] == a)
        ok = status == 507 and early_ok and run["state"] == "succeeded" and kept == len(accepted)
        failures += not ok
        print(f"disk-full: a submission while full answered {status} (want 507) after "
              f"{len(accepted)} that still fitted in SQLite's space ({kept} of them kept); the run "
              f"stored before is {'intact' if early_ok else 'LOST'}; the running run was "
              f"{state_when_full} while full (t = {(full.get('progress') or {}).get('t')}) and "
              f"ended {run['state']} after space was freed (resume answered {resumed})"
              f"{'' if ok else '  <-- FAILED'}", flush=True)
        reference = artifact(server.url, run_id, "series.csv") if ok else None
        failures += full_whole_run(server, w, filler, reference, "the data directory", 6.0)
        w.kill()
        w.wait()
    finally:
        if server:
            server.stop()
        subprocess.run(["umount", mount], check=False)
        shutil.rmtree(mount, ignore_errors=True)
    if reference is not None:
        failures += artifacts_full_whole_run(binary, reference)
    return failures


def artifacts_full_whole_run(binary, reference):
    """The artifact store on a volume of its own (a second tmpfs at DATA/artifacts), full for
    the whole run while the database takes writes: the worker keeps the run under its lease
    and completes it once space is freed, in one attempt."""
    mount = tempfile.mkdtemp(prefix="faults-tmpfs-")
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", mount], check=True)
    blobs = os.path.join(mount, "data", "artifacts")
    server = None
    try:
        os.makedirs(blobs)
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", blobs], check=True)
        server = Server(binary, os.path.join(mount, "data"), free_port())
        w = worker(binary, server.url)
        try:
            return full_whole_run(server, w, os.path.join(blobs, "filler"), reference,
                                  "the artifact volume", None)
        finally:
            w.kill()
            w.wait()
    finally:
        if server:
            server.stop()
        subprocess.run(["umount", blobs], check=False)
        subprocess.run(["umount", mount], check=False)
        shutil.rmtree(mount, ignore_errors=True)


def fill(path):
    """Writes `path` until the disk is full."""
    with open(path, "wb") as f:
        try:
            while True:
                f.write(b"\0" * (1 << 20))
                f.flush()
        except OSError:
            pass


def full_whole_run(server, w, filler, reference, what, hold):
    """`what` full from before the run's first step to past its end, then freed: the run must
    succeed once there is space, byte-identical to `reference`, with no resume. `hold`: seconds
    full; None: until the run's progress reaches t_end (the solver ran the whole run while
    nothing could be stored), and 2 s more."""
    # The worker is held while the run is leased to it and the disk is filled, so that the run
    # computes nothing before the disk is full.
    w.send_signal(signal.SIGSTOP)
    try:
        run_id = submit(server.url, kill_case("disk-full"), "full-whole-run")
        time.sleep(0.5)
        fill(filler)
    finally:
        w.send_signal(signal.SIGCONT)
    t0 = time.monotonic()
    if hold is None:
        wait_run(server.url, run_id, lambda r: r["state"] in ("succeeded", "failed", "cancelled")
                 or (r.get("progress") or {}).get("t", 0) >= 4.0 - 1e-9)
        time.sleep(2.0)
    else:
        time.sleep(hold)
    full = get_json(f"{server.url}/v1/runs/{run_id}")
    held = time.monotonic() - t0
    stored = [a["name"] for a in get_json(f"{server.url}/v1/runs/{run_id}/artifacts")["artifacts"]]
    os.remove(filler)
    run = wait_run(server.url, run_id)
    took = time.monotonic() - t0 - held
    same = (run["state"] == "succeeded" and reference is not None
            and artifact(server.url, run_id, "series.csv") == reference)
    attempts = [a.get("exit") for a in run.get("attempts", [])]
    # With the database still taking writes, the first lease holds to the end.
    ok = same and (hold is not None or (full["state"] == "running"
                                        and attempts == ["completed"]))
    print(f"disk-full: {what} full for the whole run ({held:.1f} s): {full['state']} while "
          f"full (t = {(full.get('progress') or {}).get('t')}, {len(stored)} artifacts stored), "
          f"then {run['state']} {took:.1f} s after space was freed, with no resume; attempts "
          f"{attempts}; series.csv {'byte-identical' if same else 'DIFFERENT or missing'}"
          f"{'' if ok else '  <-- FAILED'}", flush=True)
    return 0 if ok else 1


# ---------------------------------------------------------------------------------------------
# Measurements of the process under load (Linux /proc)

CLK_TCK = os.sysconf("SC_CLK_TCK")


def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def rss_parts_kib(pid):
    """(RssAnon, RssFile, RssShmem, Threads) of `pid`: the heap and stacks, pages of mapped
    files (the binary), shared memory (SQLite's WAL index, `-shm`)."""
    want = {"RssAnon:": 0, "RssFile:": 1, "RssShmem:": 2, "Threads:": 3}
    parts = [0, 0, 0, 0]
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key = line.split(maxsplit=1)[0] if line.strip() else ""
            if key in want:
                parts[want[key]] = int(line.split()[1])
    return tuple(parts)


def db_kib(data):
    """The database's files (shearflow.db, its WAL and WAL index) in `data`, in KiB."""
    return sum(os.path.getsize(os.path.join(data, f)) for f in os.listdir(data)
               if f.startswith("shearflow.db")) // 1024


def cpu_seconds(pid):
    """User + system CPU time of `pid` so far, in seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def loadavg():
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def percentile(xs, q):
    """Nearest-rank percentile of `xs` (q in 0..1)."""
    xs = sorted(xs)
    return xs[max(0, min(len(xs) - 1, int(-(-q * len(xs) // 1)) - 1))]


def fit_line(ts, ys):
    """Least-squares slope and intercept of ys(ts), and the slope's standard error."""
    n = len(ts)
    mt, my = sum(ts) / n, sum(ys) / n
    stt = sum((t - mt) ** 2 for t in ts)
    slope = sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / stt
    icpt = my - slope * mt
    resid = sum((y - icpt - slope * t) ** 2 for t, y in zip(ts, ys))
    se = (resid / (n - 2) / stt) ** 0.5 if n > 2 else float("inf")
    return slope, icpt, se


def list_all(url, query=""):
    runs, cursor = [], None
    while True:
        page = get_json(f"{url}/v1/runs?limit=100{query}" + (f"&cursor={cursor}" if cursor else ""))
        runs.extend(page["runs"])
        cursor = page.get("next_cursor")
        if not cursor:
            return runs


def metric(url, name, labels=""):
    """The sum of the samples of metric `name` whose labels contain `labels`."""
    total = 0.0
    for line in get(url + "/metrics").decode().splitlines():
        if line.startswith(name) and (line[len(name)] in " {") and labels in line:
            total += float(line.rsplit(" ", 1)[1])
    return total


# ---------------------------------------------------------------------------------------------
# soak: a steady submission rate for a long time; the server's memory must stay flat


def soak(binary, minutes, interval=1.0, every=10.0, warmup=300.0):
    warmup = min(warmup, minutes * 10.0)  # the first 5 minutes, or the first sixth
    if minutes * 60.0 - warmup < 3 * every:
        print(f"soak: {minutes} min leaves too few samples after the warm-up", file=sys.stderr)
        return 1
    data = tempfile.mkdtemp(prefix="faults-")
    server = Server(binary, data, free_port(), lease_ttl=10)
    w = worker(binary, server.url)
    pid = server.proc.pid
    ids, errors, samples, anon = [], [], [], []
    failures = 0
    print(f"soak: {minutes} min, one 8-cell Newtonian run submitted every {interval} s, one "
          f"worker; server RSS every {every} s; load {loadavg()}", flush=True)
    try:
        start = time.monotonic()
        end = start + minutes * 60.0
        next_submit = next_sample = start
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_sample:
                queued = len(get_json(server.url + "/v1/runs?state=queued&limit=100")["runs"])
                rss, cpu = rss_kib(pid), cpu_seconds(pid)
                a, fl, sh, threads = rss_parts_kib(pid)
                samples.append((now - start, rss))
                anon.append((now - start, a))
                print(f"soak t = {now - start:7.1f} s: server RSS {rss} KiB (anon {a}, file {fl}, "
                      f"shmem {sh}), {threads} threads, database {db_kib(data)} KiB, CPU "
                      f"{cpu:.1f} s, {len(ids)} submitted, {queued} queued, load {loadavg()}",
                      flush=True)
                next_sample += every
            if now >= next_submit:
                try:
                    ids.append(submit(server.url, tiny_case(f"soak-{len(ids)}")))
                except (OSError, AssertionError) as e:
                    errors.append(repr(e))
                next_submit += interval
            time.sleep(max(0.0, min(next_submit, next_sample) - time.monotonic()))
        if ids:
            wait_run(server.url, ids[-1])
            prov = json.loads(artifact(server.url, ids[0], "provenance.json"))
            print(f"soak: built from commit {find_key(prov, 'git_commit')} "
                  f"(dirty: {find_key(prov, 'git_dirty')})")
        runs = list_all(server.url)
        states = {}
        for r in runs:
            states[r["state"]] = states.get(r["state"], 0) + 1
        w.kill()
        w.wait()
        ts, ys = [t for t, _ in samples], [y for _, y in samples]
        slope, _, se = fit_line(ts, ys)
        late = [(t, y) for t, y in samples if t >= warmup]
        if len(late) < 3:
            raise RuntimeError(f"soak: {len(late)} samples after the warm-up: run it longer")
        lslope, _, lse = fit_line([t for t, _ in late], [y for _, y in late])
        flat = abs(lslope) <= 2 * lse
        aslope, _, ase = fit_line([t for t, _ in anon if t >= warmup],
                                  [y for t, y in anon if t >= warmup])
        print(f"soak: {len(ids)} submitted, {len(errors)} submissions failed {errors[:3]}, "
              f"stored {len(runs)}: {states}")
        print(f"soak: server RSS {ys[0]} KiB at the start, {ys[-1]} KiB at the end, "
              f"{min(ys)}-{max(ys)} KiB over {len(ys)} samples")
        print(f"soak: least-squares slope over all {len(ys)} samples {slope * 60:+.2f} KiB/min "
              f"(standard error {se * 60:.2f}); after the first {warmup:.0f} s "
              f"({len(late)} samples) {lslope * 60:+.2f} KiB/min (standard error "
              f"{lse * 60:.2f}), i.e. {lslope * 86400 / 1024:+.1f} MiB/day: "
              f"{'flat (within two standard errors of zero)' if flat else 'NOT flat'}")
        print(f"soak: of which anonymous memory (heap, stacks) after the warm-up "
              f"{aslope * 60:+.2f} KiB/min (standard error {ase * 60:.2f})")
        ok = not errors and states.get("succeeded", 0) == len(ids) == len(runs)
        failures += not ok
    finally:
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
    return failures


# ---------------------------------------------------------------------------------------------
# sse-hold: many subscribers of one running run, held for minutes; each must get every event


def parse_sse(lines):
    """(id, event, data) of each event in an iterable of decoded lines; comments counted."""
    events, ev, comments = [], {}, 0
    for line in lines:
        line = line.rstrip("\r\n")
        if line == "":
            if ev:
                events.append((ev.get("id"), ev.get("event"), ev.get("data")))
                ev = {}
            continue
        if line.startswith(":"):
            comments += 1
            continue
        k, _, v = line.partition(":")
        v = v[1:] if v.startswith(" ") else v
        ev[k] = ev[k] + "\n" + v if k == "data" and k in ev else v
    if ev:
        events.append((ev.get("id"), ev.get("event"), ev.get("data")))
    return events, comments


class Subscriber(threading.Thread):
    def __init__(self, host, port, run_id):
        super().__init__(daemon=True)
        self.host, self.port, self.run_id = host, port, run_id
        self.events, self.comments = [], 0
        self.connected = self.closed = None
        self.error = None

    def run(self):
        import http.client
        try:
            conn = http.client.HTTPConnection(self.host, self.port, timeout=60)
            conn.request("GET", f"/v1/runs/{self.run_id}/events",
                         headers={"Accept": "text/event-stream", **AUTH})
            resp = conn.getresponse()
            if resp.status != 200:
                raise RuntimeError(f"status {resp.status}")
            self.connected = time.monotonic()

            def lines():
                while True:
                    line = resp.readline()
                    if not line:
                        return
                    yield line.decode()
            # parse incrementally, so that a subscriber's list grows while it is held
            ev = []
            for line in lines():
                ev.append(line)
                if line.strip() == "":
                    got, c = parse_sse(ev)
                    self.events.extend(got)
                    self.comments += c
                    ev = []
            got, c = parse_sse(ev)
            self.events.extend(got)
            self.comments += c
            self.closed = time.monotonic()
            conn.close()
        except Exception as e:  # noqa: BLE001 -- recorded and reported as a failed subscriber
            self.error = repr(e)


def long_case(name):
    """A run that goes on for far longer than the hold (it is cancelled at the end): Giesekus,
    24 cells, no particle, a sample every 0.5 (about 1-3 events a second on this machine)."""
    return json.dumps({
        "name": name,
        "flow": {"re": 0.5},
        "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091},
        "numerics": {"cells": 24},
        "run": {"t_end": 5000.0, "sample_every": 0.5, "checkpoint_every": 20.0},
    })


def sse_hold(binary, subscribers, hold_s):
    import resource
    want = subscribers + 512
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard < want and os.geteuid() == 0:
        hard = want
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(want, hard)), hard))
    print(f"sse-hold: {subscribers} subscribers for {hold_s:.0f} s; fd limit "
          f"{resource.getrlimit(resource.RLIMIT_NOFILE)} (the server inherits it); "
          f"load {loadavg()}", flush=True)
    data = tempfile.mkdtemp(prefix="faults-")
    server = Server(binary, data, free_port(), lease_ttl=10)
    pid = server.proc.pid
    w = None
    failures = 0
    try:
        run_id = submit(server.url, long_case("sse-hold"))
        w = worker(binary, server.url)
        wait_run(server.url, run_id, lambda r: r.get("progress") is not None)
        rss0, cpu0, t0 = rss_kib(pid), cpu_seconds(pid), time.monotonic()
        print(f"sse-hold: run {run_id} running; server RSS {rss0} KiB, CPU {cpu0:.1f} s "
              f"before the subscribers", flush=True)
        threading.stack_size(256 * 1024)
        subs = [Subscriber("127.0.0.1", server.port, run_id) for _ in range(subscribers)]
        for s in subs:
            s.start()
        while sum(s.connected is not None or s.error is not None for s in subs) < len(subs):
            if time.monotonic() - t0 > DEADLINE:
                break
            time.sleep(0.1)
        connected = sum(s.connected is not None for s in subs)
        held_from = time.monotonic()
        rss1, cpu1 = rss_kib(pid), cpu_seconds(pid)
        print(f"sse-hold: {connected}/{subscribers} connected in {held_from - t0:.1f} s; "
              f"server RSS {rss1} KiB, {metric(server.url, 'shearflow_sse_streams'):.0f} "
              f"streams open by /metrics; load {loadavg()}", flush=True)
        last_cpu, last_t = cpu1, held_from
        while time.monotonic() - held_from < hold_s:
            time.sleep(min(60.0, hold_s - (time.monotonic() - held_from)))
            now, cpu = time.monotonic(), cpu_seconds(pid)
            counts = [len(s.events) for s in subs]
            run = get_json(f"{server.url}/v1/runs/{run_id}")
            print(f"sse-hold t = {now - held_from:5.0f} s: server RSS {rss_kib(pid)} KiB, CPU "
                  f"{100 * (cpu - last_cpu) / (now - last_t):.1f} % of a core over the last "
                  f"{now - last_t:.0f} s; run at t = {(run.get('progress') or {}).get('t')}; "
                  f"events per subscriber {min(counts)}-{max(counts)}; open "
                  f"{sum(s.closed is None and s.error is None for s in subs)}; "
                  f"load {loadavg()}", flush=True)
            last_cpu, last_t = cpu, now
        rss2, cpu2, t2 = rss_kib(pid), cpu_seconds(pid), time.monotonic()
        request("POST", f"{server.url}/v1/runs/{run_id}/cancel", "")
        run = wait_run(server.url, run_id)
        for s in subs:
            s.join(timeout=max(1.0, DEADLINE - (time.monotonic() - t2)))
        replay, _ = parse_sse(get(f"{server.url}/v1/runs/{run_id}/events").decode()
                              .splitlines(keepends=True))
        complete = sum(s.events == replay for s in subs)
        held = [s.closed - s.connected for s in subs if s.closed and s.connected]
        errors = [s.error for s in subs if s.error]
        print(f"sse-hold: run {run_id} {run['state']} after the cancel; its log holds "
              f"{len(replay)} events ({sum(e[1] == 'progress' for e in replay)} progress), "
              f"last {replay[-1][1] if replay else None}")
        print(f"sse-hold: {complete}/{subscribers} subscribers got every event, in order, and "
              f"the end; held {min(held, default=0):.0f}-{max(held, default=0):.0f} s; "
              f"keep-alives per subscriber {min(s.comments for s in subs)}-"
              f"{max(s.comments for s in subs)}; {len(errors)} errors {errors[:3]}")
        print(f"sse-hold: server RSS {rss0} KiB before the subscribers, {rss1} KiB with them "
              f"connected, {rss2} KiB at the end of the hold; server CPU "
              f"{100 * (cpu2 - cpu1) / (t2 - held_from):.1f} % of one core over the hold "
              f"({cpu2 - cpu1:.1f} s in {t2 - held_from:.0f} s)")
        failures += not (complete == subscribers and not errors and replay
                         and replay[-1][1] == "end")
    finally:
        if w:
            w.kill()
            w.wait()
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
    return failures


# ---------------------------------------------------------------------------------------------
# queue-10k: latencies of list, get and claim with a deep queue


def timed(conn, method, path, body=None, headers=None):
    start = time.perf_counter()
    conn.request(method, path, body=body, headers={**AUTH, **(headers or {})})
    resp = conn.getresponse()
    payload = resp.read()
    return time.perf_counter() - start, resp.status, payload


def queue_deep(binary, n, seed, submitters=8, gets=2000, claims=1000, walks=3):
    import http.client
    rng = random.Random(seed)
    data = tempfile.mkdtemp(prefix="faults-")
    server = Server(binary, data, free_port(), lease_ttl=30)
    claims = min(claims, n // 2)
    failures = 0
    try:
        ids, lock = [], threading.Lock()
        t0 = time.monotonic()

        def submitter(s):
            i = s
            while i < n:
                rid = submit(server.url, tiny_case(f"queued-{i}"), f"q{i}")
                with lock:
                    ids.append(rid)
                i += submitters

        threads = [threading.Thread(target=submitter, args=(s,)) for s in range(submitters)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        print(f"queue-{n}: {len(ids)} runs queued in {time.monotonic() - t0:.1f} s by "
              f"{submitters} submitters; server RSS {rss_kib(server.proc.pid)} KiB; "
              f"load {loadavg()}", flush=True)
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)

        def report(what, lat, statuses):
            ms = [x * 1000 for x in lat]
            print(f"queue-{n}: {what}: {len(ms)} requests, p50 {percentile(ms, 0.5):.2f} ms, "
                  f"p99 {percentile(ms, 0.99):.2f} ms, max {max(ms):.2f} ms; statuses "
                  f"{sorted(set(statuses))}", flush=True)
            return set(statuses)

        lat, st, listed = [], [], 0
        for _ in range(walks):
            cursor, seen = None, 0
            while True:
                dt, status, body = timed(conn, "GET", "/v1/runs?limit=100"
                                         + (f"&cursor={cursor}" if cursor else ""))
                lat.append(dt)
                st.append(status)
                page = json.loads(body)
                seen += len(page["runs"])
                cursor = page.get("next_cursor")
                if not cursor:
                    break
            listed = seen
        bad = report(f"list (GET /v1/runs?limit=100, every page, {walks} walks of "
                     f"{listed} runs)", lat, st) != {200}
        lat, st = [], []
        for _ in range(gets):
            dt, status, _ = timed(conn, "GET", f"/v1/runs/{rng.choice(ids)}")
            lat.append(dt)
            st.append(status)
        bad |= report("get (GET /v1/runs/{id}, random ids)", lat, st) != {200}
        lat, st, granted = [], [], set()
        lease = json.dumps({"worker_id": "faults-claim", "host": "faults", "wait_ms": 0,
                            "capacity": {"cores": 1, "memory_bytes": 8 << 30}})
        for _ in range(claims):
            dt, status, body = timed(conn, "POST", "/v1/worker/lease", lease,
                                     {"Content-Type": "application/json"})
            lat.append(dt)
            st.append(status)
            if status == 200:
                granted.add(json.loads(body)["run_id"])
        bad |= report(f"claim (POST /v1/worker/lease, wait_ms 0, queue {n} -> "
                      f"{n - claims})", lat, st) != {200}
        bad |= len(granted) != claims or listed != n
        print(f"queue-{n}: {len(granted)} distinct runs granted to {claims} claims; "
              f"listed {listed} of {n}; load {loadavg()}")
        failures += bad
    finally:
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
    return failures


# ---------------------------------------------------------------------------------------------
# clock-skew and net-cut: a worker whose lease ends while it still believes in it


FAKETIME_LIB = "/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1"  # Debian's `faketime`
WORKER_TOKEN = None  # the worker's bearer token, when the server has tokens


def logged_worker(binary, url, log, prefix=(), env=None):
    """A worker whose log (RUST_LOG=info) goes to the file `log`."""
    cmd = [*prefix, binary, "worker", "--server", url]
    if WORKER_TOKEN:
        cmd += ["--token", WORKER_TOKEN]
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                            env=dict(os.environ, RUST_LOG="info", RAYON_NUM_THREADS="1",
                                     NO_COLOR="1", **(env or {})))


def skew_env(seconds):
    """libfaketime: the wall clock (CLOCK_REALTIME, what chrono and SystemTime read) off by
    `seconds`; the monotonic clock left alone, as on a machine whose wall clock is wrong."""
    return {"LD_PRELOAD": FAKETIME_LIB, "FAKETIME": f"{seconds:+d}s",
            "FAKETIME_DONT_FAKE_MONOTONIC": "1"}


def find_key(doc, key):
    if isinstance(doc, dict):
        if key in doc:
            return doc[key]
        for v in doc.values():
            got = find_key(v, key)
            if got is not None:
                return got
    return None


def stale_writes(url):
    """Worker writes refused with 409 so far, by route (from /metrics)."""
    by_route = {}
    for line in get(url + "/metrics").decode().splitlines():
        if line.startswith("shearflow_http_requests_total{") and 'status="409"' in line \
                and 'route="/v1/worker/' in line:
            route = line.split('route="', 1)[1].split('"', 1)[0]
            by_route[route] = by_route.get(route, 0) + int(float(line.rsplit(" ", 1)[1]))
    return by_route


def reference(binary, url, case, logdir):
    with open(os.path.join(logdir, "reference.log"), "w") as log:
        w = logged_worker(binary, url, log)
        t0 = time.monotonic()
        ref_id = submit(url, case, "reference")
        ref = wait_run(url, ref_id)
        took = time.monotonic() - t0
        w.kill()
        w.wait()
    assert ref["state"] == "succeeded", ref
    prov = json.loads(artifact(url, ref_id, "provenance.json"))
    print(f"the reference run took {took:.1f} s; built from commit "
          f"{find_key(prov, 'git_commit')} (dirty: {find_key(prov, 'git_dirty')})", flush=True)
    return {n: artifact(url, ref_id, n) for n in ("series.csv", "particles.csv")}


def takeover_checks(url, run_id, want, t_end=4.0):
    """What must hold of a run taken over from a worker that lost its lease: succeeded,
    byte-identical, two attempts (the second restored from a checkpoint), and every output
    but the checkpoints written by the second attempt."""
    run = get_json(f"{url}/v1/runs/{run_id}")
    got = {n: artifact(url, run_id, n) for n in want}
    same = all(got[n] == want[n] for n in want)
    attempts = run.get("attempts", [])
    events = get(f"{url}/v1/runs/{run_id}/events").decode()
    restored = events.count("event: restored")
    listing = get_json(f"{url}/v1/runs/{run_id}/artifacts")["artifacts"]
    outputs = [a for a in listing if a["kind"] != "checkpoint"]
    names = [a["name"] for a in listing]
    clean = (len(names) == len(set(names))
             and all(a["attempt"] == len(attempts) for a in outputs))
    ok = (run["state"] == "succeeded" and same and len(attempts) == 2 and restored == 1
          and clean)
    return ok, run, same, attempts, restored, clean


def clock_skew(binary, trials, seed, skew=30):
    if not os.path.exists(FAKETIME_LIB):
        print(f"clock-skew: {FAKETIME_LIB} is missing (apt-get install faketime); not run")
        return 1
    rng = random.Random(seed)
    data = tempfile.mkdtemp(prefix="faults-")
    logdir = tempfile.mkdtemp(prefix="faults-logs-")
    server = Server(binary, data, free_port())
    failures = 0
    try:
        case = kill_case("clock-skew")
        want = reference(binary, server.url, case, logdir)
        for trial in range(trials):
            first = skew if trial % 2 == 0 else -skew
            at = rng.uniform(0.1, 0.6) * 4.0
            run_id = submit(server.url, case, f"trial-{trial}")
            la = open(os.path.join(logdir, f"trial-{trial}-a.log"), "w")
            lb = open(os.path.join(logdir, f"trial-{trial}-b.log"), "w")
            a = logged_worker(binary, server.url, la, env=skew_env(first))
            wait_run(server.url, run_id,
                     lambda r: (r.get("progress") or {}).get("t", 0.0) >= at
                     or r["state"] == "succeeded")
            # the run went this far on a skewed worker, heartbeating every TTL/3, without
            # losing its lease
            before = get_json(f"{server.url}/v1/runs/{run_id}")
            refused_before = stale_writes(server.url)
            # now its lease must end on the server's clock alone: the worker is stopped past
            # the TTL and the other skewed worker takes the run over
            a.send_signal(signal.SIGSTOP)
            stopped_at = (before.get("progress") or {}).get("t")
            b = logged_worker(binary, server.url, lb, env=skew_env(-first))
            wait_run(server.url, run_id, lambda r: len(r.get("attempts", [])) >= 2
                     or r["state"] == "succeeded")
            a.send_signal(signal.SIGCONT)
            run = wait_run(server.url, run_id)
            # the stopped worker's first write after SIGCONT must have been refused
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                after = stale_writes(server.url)
                refused = {r: after[r] - refused_before.get(r, 0) for r in after
                           if after[r] > refused_before.get(r, 0)}
                if refused:
                    break
                time.sleep(0.1)
            ok, run, same, attempts, restored, clean = takeover_checks(server.url, run_id, want)
            # the skew was real: the worker's own clock, as its provenance.json records it,
            # against the server's record of the attempt's start
            prov = json.loads(artifact(server.url, run_id, "provenance.json"))
            seen = None
            if attempts and attempts[-1].get("started_at") and prov.get("started_at"):
                from datetime import datetime
                t_w = datetime.fromisoformat(prov["started_at"].replace("Z", "+00:00"))
                t_s = datetime.fromisoformat(attempts[-1]["started_at"].replace("Z", "+00:00"))
                seen = (t_w - t_s).total_seconds()
            skew_seen = seen is not None and abs(seen - (-first)) < 5.0
            late = sum(refused.values())
            ok = ok and before["lost_leases"] == 0 and late >= 1 and skew_seen
            failures += not ok
            for p in (a, b):
                p.kill()
                p.wait()
            la.close()
            lb.close()
            print(f"clock-skew {trial}: worker A ({first:+d} s) ran to t = {stopped_at} with "
                  f"{before['lost_leases']} lost leases, was SIGSTOPped past the TTL; worker B "
                  f"({-first:+d} s; its provenance started_at is {seen:+.1f} s from the "
                  f"server's) took over; A's late writes refused with 409: {late} "
                  f"({refused}); {run['state']}, {len(attempts)} attempts "
                  f"({[x.get('exit') for x in attempts]}), restored {restored}, outputs by "
                  f"the last attempt only: {clean}, byte-identical: {same}"
                  f"{'' if ok else '  <-- FAILED'}", flush=True)
    finally:
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
        keep_logs(logdir, "clock-skew")
    print(f"clock-skew: {trials - failures}/{trials} taken over and byte-identical, with the "
          f"late writes refused")
    return failures


def keep_logs(logdir, kind):
    """Moves the workers' logs to FAULTS_LOGS/KIND-workers/ when FAULTS_LOGS is set."""
    dest = os.environ.get("FAULTS_LOGS")
    if dest:
        target = os.path.join(dest, f"{kind}-workers")
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(logdir, target)
    shutil.rmtree(logdir, ignore_errors=True)


NS, HOST_IF, NS_IF = "sfcut", "sfcut0", "sfcut1"
HOST_IP, NS_IP = "10.231.0.1", "10.231.0.2"


def sh(*cmd):
    subprocess.run(cmd, check=True)


def netns_up():
    """A network namespace joined to the host by a veth pair, with permanent neighbour entries
    (so that a cut drops packets silently, as a pulled cable does, instead of failing ARP)."""
    netns_down()
    sh("ip", "netns", "add", NS)
    sh("ip", "link", "add", HOST_IF, "type", "veth", "peer", "name", NS_IF)
    sh("ip", "link", "set", NS_IF, "netns", NS)
    sh("ip", "addr", "add", f"{HOST_IP}/30", "dev", HOST_IF)
    sh("ip", "link", "set", HOST_IF, "up")
    sh("ip", "netns", "exec", NS, "ip", "addr", "add", f"{NS_IP}/30", "dev", NS_IF)
    sh("ip", "netns", "exec", NS, "ip", "link", "set", NS_IF, "up")
    sh("ip", "netns", "exec", NS, "ip", "link", "set", "lo", "up")

    def mac(prefix, dev):
        out = subprocess.run([*prefix, "ip", "-j", "link", "show", dev], check=True,
                             capture_output=True, text=True).stdout
        return json.loads(out)[0]["address"]
    inside = ("ip", "netns", "exec", NS)
    sh("ip", "neigh", "replace", NS_IP, "lladdr", mac(inside, NS_IF), "dev", HOST_IF,
       "nud", "permanent")
    sh(*inside, "ip", "neigh", "replace", HOST_IP, "lladdr", mac((), HOST_IF), "dev", NS_IF,
       "nud", "permanent")


def netns_down():
    subprocess.run(["ip", "link", "del", HOST_IF], stderr=subprocess.DEVNULL, check=False)
    subprocess.run(["ip", "netns", "del", NS], stderr=subprocess.DEVNULL, check=False)


def create_token(binary, data, role):
    out = subprocess.run([binary, "token", "create", "--data", data, "--name", f"faults-{role}",
                          "--role", role], check=True, capture_output=True, text=True).stdout
    return out.strip().split()[-1]


def net_cut(binary, trials, seed, cut_s=8.0):
    global WORKER_TOKEN
    if os.geteuid() != 0:
        print("net-cut: needs root (a network namespace); not run")
        return 1
    rng = random.Random(seed)
    data = tempfile.mkdtemp(prefix="faults-")
    logdir = tempfile.mkdtemp(prefix="faults-logs-")
    server = None
    failures = 0
    try:
        netns_up()
        # bound beyond loopback, the server needs tokens
        AUTH["Authorization"] = "Bearer " + create_token(binary, data, "admin")
        WORKER_TOKEN = create_token(binary, data, "worker")
        server = Server(binary, data, free_port(), host=HOST_IP)
        case = kill_case("net-cut")
        want = reference(binary, server.url, case, logdir)
        for trial in range(trials):
            at = rng.uniform(0.1, 0.5) * 4.0
            run_id = submit(server.url, case, f"trial-{trial}")
            la = open(os.path.join(logdir, f"trial-{trial}-cut.log"), "w")
            lb = open(os.path.join(logdir, f"trial-{trial}-host.log"), "w")
            a = logged_worker(binary, server.url, la, prefix=("ip", "netns", "exec", NS))
            wait_run(server.url, run_id,
                     lambda r: (r.get("progress") or {}).get("t", 0.0) >= at
                     or r["state"] == "succeeded")
            refused_before = stale_writes(server.url)
            sh("ip", "link", "set", HOST_IF, "down")
            cut_at = time.monotonic()
            cut_t = (get_json(f"{server.url}/v1/runs/{run_id}").get("progress") or {}).get("t")
            b = logged_worker(binary, server.url, lb)
            wait_run(server.url, run_id, lambda r: len(r.get("attempts", [])) >= 2
                     or r["state"] == "succeeded")
            taken_after = time.monotonic() - cut_at
            time.sleep(max(0.0, cut_s - (time.monotonic() - cut_at)))
            sh("ip", "link", "set", HOST_IF, "up")
            run = wait_run(server.url, run_id)
            # the cut worker's requests that were in flight (or retried) reach the server now:
            # wait for the worker to log that its lease is gone, or for 40 s
            gave_up = None
            deadline = time.monotonic() + 40.0
            while time.monotonic() < deadline:
                la.flush()
                with open(la.name) as f:
                    text = f.read()
                if "lease lost" in text or "abandon" in text.lower():
                    gave_up = time.monotonic() - cut_at
                    break
                time.sleep(0.2)
            time.sleep(1.0)
            after = stale_writes(server.url)
            late = {r: after.get(r, 0) - refused_before.get(r, 0) for r in after
                    if after.get(r, 0) > refused_before.get(r, 0)}
            ok, run, same, attempts, restored, clean = takeover_checks(server.url, run_id, want)
            # the cut worker keeps its process: it must be back to asking for work, and
            # nothing it wrote late was taken (takeover_checks: the outputs are the last
            # attempt's only). Either its late writes were refused, or it gave the lease up by
            # itself before the link came back and wrote nothing late (its lease clock ran out
            # first: which of the two happens depends on the timing of its last renewal)
            alive = a.poll() is None
            ok = ok and (sum(late.values()) >= 1 or gave_up is not None) and alive
            failures += not ok
            for p in (a, b):
                p.kill()
                p.wait()
            la.close()
            lb.close()
            print(f"net-cut {trial}: cut at t = {cut_t} for {cut_s:.0f} s; taken over "
                  f"{taken_after:.1f} s after the cut; the cut worker gave up "
                  f"{'%.1f s after the cut' % gave_up if gave_up else 'NOT within 40 s'}; "
                  f"its late writes refused with 409: {late or 'none'}; {run['state']}, "
                  f"{len(attempts)} attempts ({[x.get('exit') for x in attempts]}), restored "
                  f"{restored}, outputs by the last attempt only: {clean}, byte-identical: "
                  f"{same}{'' if ok else '  <-- FAILED'}", flush=True)
    finally:
        if server:
            server.stop()
        netns_down()
        shutil.rmtree(data, ignore_errors=True)
        keep_logs(logdir, "net-cut")
    print(f"net-cut: {trials - failures}/{trials} taken over and byte-identical, with the late "
          f"writes refused (or none made)")
    return failures


KINDS = ("worker-kill", "server-kill", "disk-full", "clock-skew", "net-cut", "sse-hold",
         "queue-10k", "soak")


def main():
    if len(sys.argv) < 3 or sys.argv[2] not in KINDS:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    binary, what = sys.argv[1], sys.argv[2]
    arg = sys.argv[3] if len(sys.argv) > 3 else None
    n = int(arg) if arg and arg.isdigit() else 5
    seed = int(os.environ.get("SEED", "1"))
    started = time.monotonic()
    print(f"{what}: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, binary {binary}, "
          f"load {loadavg()}", flush=True)
    if what == "worker-kill":
        failures = worker_kill(binary, n, seed)
    elif what == "server-kill":
        failures = server_kill(binary, n, seed)
    elif what == "disk-full":
        failures = disk_full(binary, seed)
    elif what == "clock-skew":
        failures = clock_skew(binary, n, seed)
    elif what == "net-cut":
        failures = net_cut(binary, n, seed)
    elif what == "sse-hold":
        # SUBSCRIBERS [HOLD_SECONDS]
        hold = float(sys.argv[4]) if len(sys.argv) > 4 else 600.0
        failures = sse_hold(binary, int(arg) if arg else 1000, hold)
    elif what == "queue-10k":
        failures = queue_deep(binary, int(arg) if arg else 10_000, seed)
    else:
        failures = soak(binary, float(arg) if arg else 30.0)
    print(f"{what}: {time.monotonic() - started:.1f} s (seed {seed}); load {loadavg()}")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
