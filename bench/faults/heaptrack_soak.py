"""The soak's load (one 8-cell Newtonian run a second, one worker) against a server run under
heaptrack, so that its live heap can be told apart from its RSS (docs/reliability.md, "The
soak's slope, looked into"). Prints the server's RSS, the runs submitted and the database's
size every 30 s; at the end stops the server with SIGTERM so that heaptrack finishes its file.

Usage: python3 bench/faults/heaptrack_soak.py BINARY MINUTES OUT_PREFIX
  then: heaptrack_print -f OUT_PREFIX.zst [--print-leaks 1] [-M massif.out]
"""

import os
import signal
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import faults  # noqa: E402


def main(binary, minutes, out):
    data = tempfile.mkdtemp(prefix="heaptrack-soak-")
    port = faults.free_port()
    url = f"http://127.0.0.1:{port}"
    traced = subprocess.Popen(
        ["heaptrack", "-o", out, binary, "up", "--workers", "0", "--bind", f"127.0.0.1:{port}",
         "--data", data, "--lease-ttl", "10"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env=dict(os.environ, RUST_LOG="warn"))
    for _ in range(600):
        try:
            faults.get(url + "/healthz")
            break
        except OSError:
            time.sleep(0.1)
    # The server itself (heaptrack runs it as a child of its script).
    pid = None
    for p in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = open(f"/proc/{p}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if cmd and os.path.basename(cmd[0]) == os.path.basename(binary).encode() \
                and data.encode() in cmd:
            pid = int(p)
    print(f"server pid {pid}", flush=True)
    w = faults.worker(binary, url)
    start = time.monotonic()
    end = start + minutes * 60
    n, next_submit, next_sample = 0, start, start
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_sample:
            print(f"t={now - start:.0f} rss={faults.rss_kib(pid)} KiB submitted={n} "
                  f"db={faults.db_kib(data)} KiB", flush=True)
            next_sample += 30
        if now >= next_submit:
            faults.submit(url, faults.tiny_case(f"soak-{n}"))
            n += 1
            next_submit += 1.0
        time.sleep(max(0.0, min(next_submit, next_sample) - time.monotonic()))
    w.kill()
    w.wait()
    os.kill(pid, signal.SIGTERM)
    traced.wait(timeout=300)


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), sys.argv[3])
