"""Summarise a py-spy profile recorded with ``--format raw``: share of samples per thread,
and per function inclusive (anywhere on the stack) and self (on top).

Usage: ``py-spy record -r 200 --format raw --threads -o prof.raw -- python -m bridge.cli
run intersection --duration 120 --no-zenoh`` then ``python tools/pyspy_summary.py prof.raw``.
"""

from __future__ import annotations

import collections
import sys


def _name(frame: str) -> str:
    """``function (file.py:line)`` -> ``function (file.py)``: lines apart, one entry."""
    if " (" not in frame:
        return frame
    function, where = frame.split(" (", 1)
    return f"{function} ({where.split(':')[0].rsplit('/', 1)[-1]})"


def main() -> None:
    path = sys.argv[1]
    top = int(sys.argv[2]) if len(sys.argv) > 2 else 40
    inclusive: collections.Counter = collections.Counter()
    own: collections.Counter = collections.Counter()
    threads: collections.Counter = collections.Counter()
    total = 0
    with open(path, encoding="utf-8") as f:
        for line in f:
            stack, _, count = line.rstrip().rpartition(" ")
            n = int(count)
            total += n
            frames = stack.split(";")
            threads[frames[0]] += n
            for name in {_name(fr) for fr in frames[1:]}:
                inclusive[name] += n
            own[_name(frames[-1])] += n
    print(f"samples {total}")
    for thread, n in threads.most_common():
        print(f"{100 * n / total:6.1f}%  {thread}")
    print("-- inclusive")
    for name, n in inclusive.most_common(top):
        print(f"{100 * n / total:6.1f}%  {name}")
    print("-- self")
    for name, n in own.most_common(25):
        print(f"{100 * n / total:6.1f}%  {name}")


if __name__ == "__main__":
    main()
