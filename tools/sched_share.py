#!/usr/bin/env python3
# Per-thread CPU and run-queue wait of running processes over an interval.
# Usage: tools/sched_share.py SECONDS NAME=PID [NAME=PID ...]
import os, sys, time, collections
# Per-thread CPU time and run-queue wait (from /proc/.../schedstat) over an interval.
def snap(pids):
    out = {}
    for pid in pids:
        try:
            for tid in os.listdir(f'/proc/{pid}/task'):
                try:
                    comm = open(f'/proc/{pid}/task/{tid}/comm').read().strip()
                    run, wait, n = map(int, open(f'/proc/{pid}/task/{tid}/schedstat').read().split())
                    out[(pid, tid, comm)] = (run, wait)
                except Exception: pass
        except Exception: pass
    return out
labels = dict(a.split('=') for a in sys.argv[2:])
pids = [int(v) for v in labels.values()]
name = {int(v): k for k, v in labels.items()}
dur = float(sys.argv[1])
a = snap(pids); time.sleep(dur); b = snap(pids)
agg = collections.defaultdict(lambda: [0.0, 0.0])
for k, (r, w) in b.items():
    r0, w0 = a.get(k, (r, w))
    g = agg[(name[k[0]], k[2])]
    g[0] += (r - r0) / 1e9 / dur; g[1] += (w - w0) / 1e9 / dur
tot = collections.defaultdict(lambda: [0.0, 0.0])
for (proc, comm), (r, w) in agg.items():
    tot[proc][0] += r; tot[proc][1] += w
for (proc, comm), (r, w) in sorted(agg.items(), key=lambda x: -x[1][0]):
    if r > 0.01 or w > 0.01:
        print(f'{proc:<14} {comm:<18} cpu {100*r:6.1f} %  runqueue wait {100*w:6.1f} %')
for proc, (r, w) in tot.items():
    print(f'TOTAL {proc:<14} cpu {100*r:6.1f} %  runqueue wait {100*w:6.1f} %')
