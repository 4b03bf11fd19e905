"""Sets emitted by the ApproxTimeSync replica in each mode on randomised ordinary streams.

Streams (ros.md §2.5 style): a 10 Hz cloud and 1-2 cameras at 10 Hz (or 12 Hz), stamp
jitter 0-10 ms, camera offset 0-40 ms, 15 % drops, 0-150 ms arrival latency (so arrivals
reorder). ``compat`` is message_filters' behaviour (verified equal on 7,200 scenarios);
``safe`` drops queued messages not newer than the last set; every mode's sets are also
counted *monotonic* (cloud stamp newer than every earlier set's), the ones the pipeline
can publish. Prints one JSON line.

Usage: ``python bench/sync_modes.py [--scenarios 300]``.
"""
import argparse
import json
import random

from scafusion_ros.sync import ApproxTimeSync

MS = 1_000_000


def scenario(rng):
    n_cam = rng.choice([1, 2])
    cam_hz = rng.choice([10.0, 12.0])
    offset = rng.uniform(0, 40) * MS
    events = []
    for k in range(100):
        t = int(k * 100 * MS + rng.uniform(0, 10) * MS)
        if rng.random() > 0.15:
            events.append((t + rng.uniform(0, 150) * MS, 0, t))
    for i in range(n_cam):
        period = 1000 / cam_hz
        for k in range(int(10_000 / period)):
            t = int(k * period * MS + offset + rng.uniform(0, 10) * MS)
            if rng.random() > 0.15:
                events.append((t + rng.uniform(0, 150) * MS, 1 + i, t))
    events.sort()
    return 1 + n_cam, events


def run(n, events, compat, queue, slop):
    s = ApproxTimeSync(n, queue, slop, strict_compat=compat, stamp_getter=lambda m: m)
    sets, mono, last = 0, 0, None
    for _, i, t in events:
        out = s.add(i, t)
        if out:
            sets += 1
            if last is None or out[0] > last:
                mono += 1
                last = out[0]
    return sets, mono


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument('--scenarios', type=int, default=300)
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    tot = {'compat': [0, 0], 'safe': [0, 0]}
    for _ in range(args.scenarios):
        n, ev = scenario(rng)
        queue, slop = rng.choice([3, 5, 10]), rng.choice([0.03, 0.05, 0.06, 0.1])
        for mode, compat in (('compat', True), ('safe', False)):
            a, b = run(n, ev, compat, queue, slop)
            tot[mode][0] += a
            tot[mode][1] += b
    c_sets, c_mono = tot['compat']
    s_sets, s_mono = tot['safe']
    print(json.dumps({'scenarios': args.scenarios, 'compat_sets': c_sets,
                      'compat_monotonic_sets': c_mono, 'safe_sets': s_sets,
                      'safe_monotonic_sets': s_mono,
                      'safe_lost_vs_compat': round(1 - s_sets / c_sets, 3),
                      'safe_lost_vs_compat_monotonic': round(1 - s_mono / c_mono, 3)}))


if __name__ == '__main__':
    main()
