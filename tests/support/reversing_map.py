"""A ``ctx.map`` stand-in that checks what a sharded stage hands to its workers."""

from __future__ import annotations

import pickle


class ReversingMap:
    """A ``ctx.map`` with 3 workers' worth of parallelism that runs items last to first, each function, item and
    result through pickle (as a process pool sends them), and returns the results in item order: a stage that
    depends on the order its shards run in, or sends a worker something a process cannot receive, fails."""

    parallelism = 3

    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, fn, items):
        items = [pickle.loads(pickle.dumps(x)) for x in items]
        self.calls.append(len(items))
        fn = pickle.loads(pickle.dumps(fn))  # module-level functions only
        out = [pickle.loads(pickle.dumps(fn(x))) for x in reversed(items)]
        return out[::-1]
