"""Seeds the server that schemathesis tests (.ci/schemathesis.sh) with finished runs, so that
the answers it checks include real artifacts, provenance and bundles, not only 404s.

Submits two tiny 8-cell Newtonian runs (one with a checkpoint, field snapshots and profiles:
every kind of artifact the service stores), waits until the server's local worker has finished
both, and writes the server's OpenAPI document with `examples` added to the path parameters of
the run routes: the seeded runs' ids, and every artifact name they hold. Only examples are
added (schemathesis's examples and coverage phases try them); every response the document
defines is the server's own, so each answer is still checked against the real document.

Usage: python3 .ci/schemathesis_seed.py URL OUT.json   (the standard library only)
"""

import json
import sys
import time
import urllib.request

CASES = [
    {"name": "schemathesis-seed-1", "flow": {"re": 0.5}, "fluid": {"model": "newtonian"},
     "numerics": {"cells": 8},
     "run": {"t_end": 0.1, "sample_every": 0.05, "checkpoint_every": 0.05},
     "output": {"fields_every": 0.1, "profiles_every": 0.05}},
    {"name": "schemathesis-seed-2", "flow": {"re": 0.5}, "fluid": {"model": "newtonian"},
     "numerics": {"cells": 8}, "run": {"t_end": 0.1, "sample_every": 0.05}},
]
DEADLINE_S = 120.0


def call(url, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method="GET" if body is None else "POST")
    if body is not None:
        req.add_header("content-type", "application/json")
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def main(url, out):
    ids = [call(f"{url}/v1/runs", case)["id"] for case in CASES]
    start = time.monotonic()
    for run_id in ids:
        while True:
            state = call(f"{url}/v1/runs/{run_id}")["state"]
            if state == "succeeded":
                break
            if state in ("failed", "cancelled"):
                raise SystemExit(f"seed run {run_id} ended {state}")
            if time.monotonic() - start > DEADLINE_S:
                raise SystemExit(f"seed run {run_id} still {state} after {DEADLINE_S:.0f} s")
            time.sleep(0.2)
    names = sorted({a["name"] for run_id in ids
                    for a in call(f"{url}/v1/runs/{run_id}/artifacts")["artifacts"]})
    doc = call(f"{url}/openapi.json")
    for path, ops in doc["paths"].items():
        if not path.startswith("/v1/runs/{id}"):
            continue
        for op in ops.values():
            for param in op.get("parameters", []):
                if param["in"] != "path":
                    continue
                if param["name"] == "id":
                    param["schema"]["examples"] = ids
                elif param["name"] == "name":
                    param["schema"]["examples"] = names
    with open(out, "w") as f:
        json.dump(doc, f)
    print(f"seeded runs {ids} in {time.monotonic() - start:.1f} s; artifacts: {', '.join(names)}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
