"""The calls left in the compiled lockstep step, and how many scalar arguments each one passes.

    python benchmarks/bench_call_args.py [--min-args 50]

numba passes a named tuple of arrays to a function it has not inlined as separate scalars (7-11
for each array), so a call's argument count is its cost (docs/compiled-step.md, "Calls: inline
the hot path"). This script compiles a 0.01 s paper run in an empty numba cache (numba does not
give the LLVM IR of cached code; about two minutes on 2 cores), then reads the LLVM IR of
`run_chunk` and prints every call in its body that passes at least --min-args arguments: the
callee, its arguments, and how many call sites it has there. It prints the function's own
argument count too (`run_chunk`, called from Python once a chunk).
"""
from __future__ import annotations

import argparse
import collections
import os
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _short(symbol: str) -> str:
    """`_ZN9wmr_cosim5cosim4step4node4_actB4v203...` -> `wmr_cosim.cosim.step.node._act`."""
    m = re.match(r"_ZN((?:\d+[A-Za-z_][A-Za-z0-9_]*?)+)B\d", symbol) or re.match(r"_ZN((?:\d+\w+?)+)E", symbol)
    if not m:
        return symbol[:60]
    parts, s = [], m.group(1)
    while s:
        n = re.match(r"\d+", s)
        if not n:
            break
        k = int(n.group())
        s = s[n.end():]
        parts.append(s[:k])
        s = s[k:]
    return ".".join(parts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--min-args", type=int, default=50)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        os.environ["NUMBA_CACHE_DIR"] = cache  # before numba is imported: a fresh cache, so the IR is there
        from wmr_cosim.cosim.scenario import load_scenario
        from wmr_cosim.cosim.step import chunk
        from wmr_cosim.cosim.step.lockstep import Cosimulation

        sc = load_scenario(ROOT / "scenarios" / "paper-cooperative.toml").replace_run(duration=0.01)
        print("compiling the lockstep step in an empty cache ...", file=sys.stderr, flush=True)
        with Cosimulation(sc, log_path=Path(out) / "bus.log.gz") as sim:
            sim.run()
        sig = chunk.run_chunk.signatures[0]
        ir = chunk.run_chunk.inspect_llvm(sig)
    m = re.search(r"define [^\n]*@(\S*run_chunk\S*?)\(([^\n]*)\)[^\n]*\{", ir)
    if m is None:
        print("error: run_chunk's body is not in the IR", file=sys.stderr)
        return 1
    body = ir[m.end():ir.index("\n}\n", m.end())]
    print(f"run_chunk itself: {m.group(2).count(',') + 1} arguments")
    calls: collections.Counter = collections.Counter()
    for c in re.finditer(r"call [^@\n]*@(\S+?)\((.*)\)", body):
        n = c.group(2).count(",") + 1
        if n >= args.min_args:
            calls[(_short(c.group(1)), n)] += 1
    print(f"calls in its body with at least {args.min_args} arguments:")
    print(f"{'arguments':>10} {'call sites':>11}  callee")
    for (name, n), k in sorted(calls.items(), key=lambda x: (-x[0][1], x[0][0])):
        print(f"{n:10d} {k:11d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
