#!/usr/bin/env python3
"""How much of a run one thread ran alone, and in what code (docs/performance.md, "Both cores
on the small layers").

A sampling profile says where the samples go, not when a core waits. Record the scheduler's
switches and the CPU clock together, system-wide, then classify each sample of the busiest
thread by whether the second-busiest was on a CPU at that instant:

    perf record -a -e sched:sched_switch -e cpu-clock/freq=1999/ --call-graph dwarf,16384 \\
        -o lone.data BINARY ARGS...
    perf script -i lone.data -F comm,tid,cpu,time,event,trace,ip,sym > lone.txt
    scripts/lone_time.py lone.txt --comm throughput --skip 0.25 --frames kernels:: model::

It prints the share of the busy thread's samples taken while the other was off-CPU, and for
each `--frames` pattern (a substring of a frame's name) the share of the run in which a frame
matching it was on the busy thread's stack: in all, and alone. `--skip` drops that fraction of
the run from its start (set-up, a first row of the bench). Standard library only.
"""

import argparse
import bisect
import collections
import re
import sys

HEADER = re.compile(r"^(.+?)\s+(\d+)\s+\[(\d+)\]\s+([\d.]+):\s+(\S+):\s*(.*)$")
SWITCH = re.compile(r"prev_pid=(\d+) .*==> next_comm=.+? next_pid=(\d+)")


def frame_name(line):
    """A call-graph line's function name, without its address and offset."""
    name = line.split(None, 1)[1] if " " in line else line
    name = re.sub(r"\+0x[0-9a-f]+", "", name)
    return re.sub(r" \(.*\)$", "", name)


def read(path, comm):
    """The samples of threads whose command starts with `comm`, `(tid, time, frames)`, and the
    scheduler's switches, `(time, prev_tid, next_tid)`."""
    samples, switches, current = [], [], None
    with open(path, errors="replace") as f:
        for line in f:
            if not line.strip():
                continue
            if line[0] != "\t":
                if current:
                    samples.append(current)
                current = None
                m = HEADER.match(line)
                if not m:
                    continue
                name, tid, _cpu, t, event, rest = m.groups()
                if event.startswith("sched:"):
                    s = SWITCH.search(rest)
                    if s:
                        switches.append((float(t), int(s[1]), int(s[2])))
                elif name.startswith(comm):
                    current = (int(tid), float(t), [])
            elif current is not None:
                current[2].append(frame_name(line.strip()))
    if current:
        samples.append(current)
    return samples, switches


def on_cpu_intervals(switches, tid):
    """The intervals in which `tid` was on a CPU, in time order."""
    start, out = None, []
    for t, prev, nxt in switches:
        if prev == tid and start is not None:
            out.append((start, t))
            start = None
        if nxt == tid:
            start = t
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("script", help="`perf script` output with sched_switch and cpu-clock samples")
    ap.add_argument("--comm", required=True, help="the recorded program's command (a prefix)")
    ap.add_argument("--skip", type=float, default=0.0, help="fraction of the run to drop from its start")
    ap.add_argument("--frames", nargs="*", default=[], help="substrings of frame names to report")
    a = ap.parse_args()
    samples, switches = read(a.script, a.comm)
    counts = collections.Counter(s[0] for s in samples).most_common(2)
    if len(counts) < 2:
        sys.exit(f"{a.script}: fewer than two threads of {a.comm!r} sampled")
    (busy, _), (other, _) = counts
    intervals = on_cpu_intervals(switches, other)
    if not intervals:
        sys.exit(f"{a.script}: no scheduler switches of thread {other} (record sched:sched_switch with -a)")
    starts = [s for s, _ in intervals]

    def running(t):
        i = bisect.bisect_right(starts, t) - 1
        return i >= 0 and intervals[i][1] >= t

    t0, t1 = min(s[1] for s in samples), max(s[1] for s in samples)
    lo = t0 + (t1 - t0) * a.skip
    mine = [s for s in samples if s[0] == busy and s[1] >= lo]
    alone = [s for s in mine if not running(s[1])]
    print(f"thread {busy}: {len(mine)} samples, {100 * len(alone) / len(mine):.1f}% while thread {other} was off-CPU")
    for pattern in a.frames:
        n_all = sum(1 for s in mine if any(pattern in f for f in s[2]))
        n_alone = sum(1 for s in alone if any(pattern in f for f in s[2]))
        print(f"  {pattern:50s} {100 * n_all / len(mine):5.1f}% of the run, {100 * n_alone / len(mine):5.1f}% alone")


if __name__ == "__main__":
    main()
