"""The fused kernel's defaults chosen from one GPU call's measurements, by the criterion stated
before the call (BENCHMARKS.md, seventh session).

    python -m benchmarks.choose_kernel --results DIR [--apply]

Reads ``DIR/train_call/train_call.json`` (:mod:`benchmarks.train_call`: the paper-scale train
call per variant, each in a fresh process, some variants repeated) and ``DIR/blocks/kernel.json``
(:mod:`benchmarks.kernel`: learner steps/s per run count, runs per GPU program and kernel
variant). A candidate (draws layout, runs per GPU program) wins over the library's default if
its median train call (from the call to its return) is shorter and the kernel path keeps at
least :data:`MIN_STEPS_PER_S` learner steps/s at each of those run counts with it; of several,
the shortest train call wins. Writes ``DIR/choice.json``; ``--apply`` then writes the winner
into ``jaxattn/chunk_pallas.py`` (``BLOCK``, ``DRAWS_LAYOUT``) of this working copy, so that
the steps after it in ``benchmarks/gpu.sh`` measure the code as it would be with that default.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from pathlib import Path

# (draws layout, runs per GPU program) -> its benchmarks.train_call variant
CANDIDATES = {
    ("steps", 128): "call",
    ("steps", 4): "call_block_4",
    ("lanes", 128): "call_lanes",
    ("lanes", 4): "call_lanes_block_4",
}
DEFAULT = ("steps", 128)
MIN_STEPS_PER_S = {30_000: 5e9, 999_999: 4e9}
SOURCE = Path(__file__).resolve().parent.parent / "jaxattn" / "chunk_pallas.py"


def train_call_s(rows: list[dict], variant: str) -> float | None:
    """The median time from the call to its return of ``variant``'s fresh-process runs."""
    times = [dict(r["marks"])["returned"] for r in rows
             if r.get("variant") == variant and "error" not in r and "marks" in r]  # fmt: skip
    return statistics.median(times) if times else None


def steps_per_s(rows: list[dict], runs: int, layout: str, block: int) -> float | None:
    """The kernel path's learner steps/s at ``runs`` with that layout and block (the library's
    other kernel fields), or None if not measured."""
    for r in rows:
        kernel = r.get("kernel") or {}
        rest = {k: v for k, v in kernel.items() if k != "draws_layout"}
        if (r.get("runs") == runs and r.get("block") == block and not rest and "error" not in r
                and not r.get("compiler_options")
                and kernel.get("draws_layout", "steps") == layout):  # fmt: skip
            return r["steps_per_s"]
    return None


def choose(train_rows: list[dict], kernel_rows: list[dict]) -> dict:
    out = {"default": list(DEFAULT), "candidates": []}
    base = train_call_s(train_rows, CANDIDATES[DEFAULT])
    best, best_s = DEFAULT, base
    for cand, variant in CANDIDATES.items():
        s = train_call_s(train_rows, variant)
        tput = {n: steps_per_s(kernel_rows, n, *cand) for n in MIN_STEPS_PER_S}
        keeps = all(t is not None and t >= MIN_STEPS_PER_S[n] for n, t in tput.items())
        shorter = s is not None and base is not None and s < base
        out["candidates"].append({"layout": cand[0], "block": cand[1], "train_call_s": s,
                                  "steps_per_s": tput, "keeps_throughput": keeps,
                                  "shorter_than_default": shorter})  # fmt: skip
        if cand != DEFAULT and shorter and keeps and s < best_s:
            best, best_s = cand, s
    out["chosen"] = list(best)
    return out


def apply(layout: str, block: int, source: Path = SOURCE) -> None:
    text = source.read_text()
    text, n1 = re.subn(r"^BLOCK = \d+", f"BLOCK = {block}", text, count=1, flags=re.M)
    text, n2 = re.subn(r'^DRAWS_LAYOUT = "\w+"', f'DRAWS_LAYOUT = "{layout}"', text, count=1,
                       flags=re.M)  # fmt: skip
    if (n1, n2) != (1, 1):
        raise SystemExit(f"choose_kernel: BLOCK / DRAWS_LAYOUT not found in {source}")
    source.write_text(text)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m benchmarks.choose_kernel")
    p.add_argument("--results", type=Path, required=True)
    p.add_argument("--apply", action="store_true")
    args = p.parse_args(argv)
    paths = [
        args.results / "train_call" / "train_call.json",
        args.results / "blocks" / "kernel.json",
    ]
    missing = [str(x) for x in paths if not x.is_file()]
    if missing:  # a step before this one did not run (or was cut off): the default stays
        raise SystemExit(f"choose_kernel: no {' or '.join(missing)}; the default stays")
    train_rows = json.loads(paths[0].read_text())
    kernel_rows = json.loads(paths[1].read_text()).get("scaling", [])
    out = choose(train_rows, kernel_rows)
    (args.results / "choice.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out), flush=True)
    if args.apply and tuple(out["chosen"]) != DEFAULT:
        apply(*out["chosen"])
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
