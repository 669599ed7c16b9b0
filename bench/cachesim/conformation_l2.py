#!/usr/bin/env python3
"""An LRU model of the L2 under the conformation update's block loop (docs/performance.md,
"The 128³ conformation block and the velocity planes' cache sets").

It replays, line by line, the rows that `conformation::convect_in_blocks` reads and writes for
one task (a block of B y-planes, z-rows outside, planes inside), in its order: pass 1's rows
of Cⁿ and the face velocities for each of the six components, pass 2's seventeen velocity
rows, Cⁿ and the output rows, and a scratch row. Addresses follow the solver's layouts: the
velocity fields `(j·nz + k)·nx + i` with an optional pad after each plane (`--vpad`, bytes;
the solver has none today), the conformation fields in `ConfLayout` (64 values of padding
after each component plane). It counts the misses of a set-associative LRU cache (default:
1 MiB, 16 ways, 64-byte lines: the L2 of the 2-vCPU Zen 5 VM) per cell, split into the
velocity rows and the rest. It does not model L1, prefetchers, other stages or other
threads: it compares layouts and block sizes, it does not predict a time.

  python3 bench/cachesim/conformation_l2.py --blocks 16,8,4,2 --vpad 0,4160 --seeds 0,1,2
"""
import argparse
import random
from collections import OrderedDict

LINE = 64


def simulate(n, block, vpad, seed, cache_bytes, ways, k_rows=24, j0=48):
    """Bytes missed per cell (velocity, rest) over `k_rows` z-rows of one block."""
    row = n * 8
    plane = n * n * 8
    stride = (n * n + 64) * 8 if (n * n) % 512 == 0 else n * n * 8  # ConfLayout
    rng = random.Random(seed)
    # Heap blocks a little over a field apart (16-byte granules), mmap'd blocks page-aligned.
    # (seed 0: back to back, 16-byte headers; other seeds: random offsets).
    field = (n + 1) * (plane + vpad) + 16
    off = (lambda: rng.randrange(4096) * 16) if seed else (lambda: 0)
    u0 = 0x7F0000000000 + off()
    v0 = u0 + field + off()
    w0 = v0 + field + off()
    c_old = 0x7E0000000000 + (rng.randrange(16) * 4096 if seed else 0)
    c_new = 0x7D0000000000 + (rng.randrange(16) * 4096 if seed else 0)
    scratch = 0x600000
    sets = cache_bytes // LINE // ways
    cache = [OrderedDict() for _ in range(sets)]
    missed = [0, 0]

    def touch(addr, kind):
        for a in range(addr, addr + row, LINE):
            line = a // LINE
            s = cache[line % sets]
            if line in s:
                s.move_to_end(line)
            else:
                missed[kind] += LINE
                s[line] = True
                if len(s) > ways:
                    s.popitem(last=False)

    def vel(base, j, k):
        return base + j * (plane + vpad) + k * row

    def conf(base, c, j, k):
        return base + (6 * j + c) * stride + k * row

    for k in range(k_rows):
        km, kp, kpp = (k - 1) % n, (k + 1) % n, (k + 2) % n
        # y-faces below the block's first plane
        for c in range(6):
            for jj in (j0 - 2, j0 - 1, j0, j0 + 1):
                touch(conf(c_old, c, jj, k), 1)
        touch(vel(v0, j0, k), 0)
        for jl in range(block):
            j = j0 + jl
            # pass 1: x-, y- and z-face fluxes of each component
            for c in range(6):
                touch(conf(c_old, c, j, k), 1)
                touch(scratch, 1)
                touch(vel(u0, j, k), 0)
                for jj in (j - 1, j + 1, j + 2):
                    touch(conf(c_old, c, jj, k), 1)
                for kk in (km, kp, kpp):
                    touch(conf(c_old, c, j, kk), 1)
                touch(vel(v0, j + 1, k), 0)
                touch(vel(w0, j, kp), 0)
            # pass 2: the velocity gradient's rows, then Cⁿ and the output
            for base, jj, kk in (
                (u0, j, k), (u0, j + 1, k), (u0, j - 1, k), (u0, j, kp), (u0, j, km),
                (v0, j, k), (v0, j + 1, k), (v0, j, kp), (v0, j + 1, kp), (v0, j, km),
                (v0, j + 1, km), (w0, j, k), (w0, j, kp), (w0, j + 1, k), (w0, j + 1, kp),
                (w0, j - 1, k), (w0, j - 1, kp),
            ):
                touch(vel(base, jj, kk), 0)
            for c in range(6):
                touch(conf(c_old, c, j, k), 1)
                touch(conf(c_new, c, j, k), 1)
    cells = block * k_rows * n
    return missed[0] / cells, missed[1] / cells


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=128, help="cells per direction")
    p.add_argument("--blocks", default="16", help="planes per task, comma-separated")
    p.add_argument("--vpad", default="0", help="bytes after each velocity plane, comma-separated")
    p.add_argument("--seeds", default="0", help="placements of the fields, comma-separated")
    p.add_argument("--cache", type=int, default=1 << 20, help="cache bytes")
    p.add_argument("--ways", type=int, default=16, help="ways (cache/64 for fully associative)")
    a = p.parse_args()
    print("| B | velocity pad (B) | seed | velocity misses (B/cell) | rest (B/cell) | total |")
    print("|---|---|---|---|---|---|")
    for block in map(int, a.blocks.split(",")):
        for vpad in map(int, a.vpad.split(",")):
            for seed in map(int, a.seeds.split(",")):
                vm, rm = simulate(a.n, block, vpad, seed, a.cache, a.ways)
                print(f"| {block} | {vpad} | {seed} | {vm:.1f} | {rm:.1f} | {vm + rm:.1f} |")


if __name__ == "__main__":
    main()
