#!/usr/bin/env python3
"""The fault campaign (issue 19 §2): break the service on purpose and check that nothing is lost.

    python3 bench/faults/faults.py BINARY worker-kill N      # N SIGKILLs of workers mid-run
    python3 bench/faults/faults.py BINARY server-kill N      # N SIGKILLs of the server under load
    python3 bench/faults/faults.py BINARY disk-full          # the data directory fills up (needs root: a tmpfs)

Standard library only. Each trial starts its own `shearflow up` on a free port with a fresh
data directory, prints one line per trial and a summary, and exits non-zero when any trial
lost or changed something. `.ci/faults.sh` runs a short version (5 trials of each of the first
two); docs/reliability.md has the long runs' results.

- worker-kill: a reference run of a small case (Giesekus, 16 cells, a free spheroid,
  checkpoints every few dozen steps) runs uninterrupted; then each trial submits the same case,
  SIGKILLs its worker at a random time in the middle of the run (drawn from the seed, between
  10 % and 90 % of t_end), starts a new worker, and checks that the run succeeds with an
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
  resumes and succeeds once space is freed.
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

    def __init__(self, binary, data, port, lease_ttl=1.5):
        self.binary, self.data, self.port, self.lease_ttl = binary, data, port, lease_ttl
        self.url = f"http://127.0.0.1:{port}"
        self.proc = None
        self.start()

    def start(self):
        self.proc = subprocess.Popen(
            [self.binary, "up", "--workers", "0", "--bind", f"127.0.0.1:{self.port}",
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


def request(method, url, body=None, headers=None, timeout=10.0):
    data = None if body is None else body.encode()
    req = urllib.request.Request(url, data=data, method=method, headers=headers or {})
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


def kill_case(name):
    """A run of several seconds with a checkpoint every 0.25 time units (~60 steps): Giesekus,
    24 cells, a free spheroid (b = 3 h) off the mid-plane."""
    return json.dumps({
        "name": name,
        "flow": {"re": 0.5},
        "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091},
        "numerics": {"cells": 24},
        "run": {"t_end": 4.0, "sample_every": 0.05, "checkpoint_every": 0.25},
        "particles": [{"a": 0.25, "b": 0.125, "position": [0.5, 0.1, 0.5],
                       "orientation": [0.0, 0.31, 0.95], "motion": "free"}],
    })


def worker_kill(binary, trials, seed):
    rng = random.Random(seed)
    data = tempfile.mkdtemp(prefix="faults-")
    server = Server(binary, data, free_port())
    failures = 0
    try:
        case = kill_case("worker-kill")
        ref_id = submit(server.url, case, "reference")
        w = worker(binary, server.url)
        t0 = time.monotonic()
        ref = wait_run(server.url, ref_id)
        print(f"worker-kill: the reference run took {time.monotonic() - t0:.1f} s", flush=True)
        w.kill()
        w.wait()
        assert ref["state"] == "succeeded", ref
        want = {n: artifact(server.url, ref_id, n) for n in ("series.csv", "particles.csv")}
        t_end = 4.0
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
    try:
        data = os.path.join(mount, "data")
        server = Server(binary, data, free_port())
        early = submit(server.url, tiny_case("before-the-disk-filled"), "early")
        w = worker(binary, server.url)
        wait_run(server.url, early)
        early_series = artifact(server.url, early, "series.csv")
        # a run in the middle of its work when the disk fills up completely
        run_id = submit(server.url, kill_case("disk-full"), "disk-full")
        wait_run(server.url, run_id, lambda r: (r.get("progress") or {}).get("t", 0) > 0.5)
        filler = os.path.join(mount, "filler")
        with open(filler, "wb") as f:
            try:
                while True:
                    f.write(b"\0" * (1 << 20))
                    f.flush()
            except OSError:
                pass
        try:
            status = request("POST", server.url + "/v1/runs", tiny_case("while-full"),
                             {"Content-Type": "application/json"})[0]
        except urllib.error.HTTPError as e:
            status = e.code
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
        w.kill()
        w.wait()
        ok = status == 507 and early_ok and run["state"] == "succeeded"
        failures += not ok
        print(f"disk-full: a submission while full answered {status} (want 507); the run "
              f"stored before is {'intact' if early_ok else 'LOST'}; the running run was "
              f"{state_when_full} while full (t = {(full.get('progress') or {}).get('t')}) and "
              f"ended {run['state']} after space was freed (resume answered {resumed})"
              f"{'' if ok else '  <-- FAILED'}")
    finally:
        if server:
            server.stop()
        subprocess.run(["umount", mount], check=False)
        shutil.rmtree(mount, ignore_errors=True)
    return failures


def main():
    if len(sys.argv) < 3 or sys.argv[2] not in ("worker-kill", "server-kill", "disk-full"):
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    binary, what = sys.argv[1], sys.argv[2]
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    seed = int(os.environ.get("SEED", "1"))
    started = time.monotonic()
    if what == "worker-kill":
        failures = worker_kill(binary, n, seed)
    elif what == "server-kill":
        failures = server_kill(binary, n, seed)
    else:
        failures = disk_full(binary, seed)
    print(f"{what}: {time.monotonic() - started:.1f} s (seed {seed})")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
