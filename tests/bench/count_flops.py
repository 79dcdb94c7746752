#!/usr/bin/env python3
"""Exact floating-point operation count of one hopper substep, for the flop floor.

Runs ``env/examples/substep_ops`` (a hopper standing on its leg, the workload
``stance bench --physics`` times) under valgrind's callgrind twice, for 0 and
``--substeps`` substeps, with instruction-level counts; disassembles every
executed instruction of the example and of the shared libraries it ran (libm's sin and
cos included) with objdump; and classifies what the extra substeps executed: each
scalar double add/sub/mul/div/sqrt/min/max is one flop, a scalar FMA two, packed forms
one (or two, for FMA) per lane. Needs valgrind and binutils (``apt-get install valgrind
binutils``) and a release build of the example::

    cargo build --release -p stance-env --example substep_ops
    python3 tests/bench/count_flops.py target/release/examples/substep_ops

``env/examples/lane_ops`` runs the lane kernel's workload, W hoppers at once (``--arg lanes``)
or one at a time (``--arg scalar``); counts are then per environment-substep. FP
arithmetic instructions are also split by width, which shows how much of each vector
the lanes fill.

The machine has no hardware counters (a VM), so this is how the floor is measured.
"""

from __future__ import annotations

import argparse
import functools
import re
import subprocess
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

ARITH = ("add", "sub", "mul", "div", "sqrt", "min", "max")
LANE_BITS = {"x": 128, "y": 256, "z": 512}


def flops_of(mnemonic: str, operands: str) -> tuple[str, int] | None:
    """(class, flops) of one AT&T-syntax instruction, or None if it does no FP arithmetic."""
    m = mnemonic.removeprefix("v")
    fma = re.fullmatch(r"f(n?)m(add|sub)(sub|add)?(132|213|231)(s|p)(d|s)", m)
    if fma:
        scalar, width = fma.group(5) == "s", fma.group(6)
        return _counted("fma", scalar, width, operands, 2)
    plain = re.fullmatch(rf"({'|'.join(ARITH)})(s|p)(d|s)", m)
    if plain:
        scalar, width = plain.group(2) == "s", plain.group(3)
        return _counted(plain.group(1), scalar, width, operands, 1)
    return None


def _counted(op: str, scalar: bool, width: str, operands: str, per_lane: int) -> tuple[str, int]:
    precision = "double" if width == "d" else "single"
    if scalar:
        return f"{op} scalar {precision}", per_lane
    register = re.search(r"%([xyz])mm", operands)
    bits = LANE_BITS[register.group(1)] if register else 128
    lanes = bits // (64 if width == "d" else 32)
    return f"{op} packed {precision}", per_lane * lanes


def width_of(mnemonic: str, operands: str) -> str:
    """An FP arithmetic instruction's width: scalar, or its vector register's bits."""
    if re.search(r"s[ds]$", mnemonic) and not re.search(r"p[ds]$", mnemonic):
        return "scalar"
    register = re.search(r"%([xyz])mm", operands)
    return f"{LANE_BITS[register.group(1)] if register else 128}-bit packed"


def callgrind(binary: Path, substeps: int, out: Path, extra: list[str]) -> int:
    """Runs the example under callgrind, writing per-instruction counts to ``out``;
    returns the environments it steps per substep (its ``environments per substep: W``
    line, 1 when it prints none)."""
    run = subprocess.run(
        [
            "valgrind",
            "--tool=callgrind",
            "--dump-instr=yes",
            "--dump-line=no",
            "--compress-pos=no",
            "--compress-strings=no",
            f"--callgrind-out-file={out}",
            str(binary),
            str(substeps),
            *extra,
        ],
        capture_output=True,
        check=True,
        text=True,
    )
    found = re.search(r"environments per substep: (\d+)", run.stdout)
    return int(found.group(1)) if found else 1


def executed(path: Path) -> dict[str, Counter[int]]:
    """Instruction address → times executed, per object file (self cost; calls skipped)."""
    counts: dict[str, Counter[int]] = defaultdict(Counter)
    obj = ""
    skip_next = False
    for line in path.read_text().splitlines():
        if line.startswith("ob="):
            obj = line[3:]
        elif line.startswith("calls="):
            skip_next = True  # the next cost line is the call's inclusive cost
        elif line[:1].isdigit() or line.startswith("0x"):
            if skip_next:
                skip_next = False
                continue
            address, cost = line.split()[:2]
            counts[obj][int(address, 0)] += int(cost)
    return counts


@functools.cache
def disassembly(obj: str) -> dict[int, tuple[str, str]]:
    """File address → (mnemonic, operands) of every instruction in ``obj`` (once per run
    of the script: both callgrind runs execute the same objects)."""
    text = subprocess.run(
        ["objdump", "-d", "--no-show-raw-insn", obj], capture_output=True, text=True, check=True
    ).stdout
    out = {}
    for line in text.splitlines():
        m = re.match(r"\s*([0-9a-f]+):\s+(\S+)\s*(.*)", line)
        if m:
            out[int(m.group(1), 16)] = (m.group(2), m.group(3))
    return out


def classify(counts: dict[str, Counter[int]]) -> Counter[str]:
    """Flops by class, and all instructions, over every object (callgrind reports
    addresses relative to each object file, as objdump does)."""
    total: Counter[str] = Counter()
    for obj, per_address in counts.items():
        total["instructions (all kinds)"] += sum(per_address.values())
        if not Path(obj).exists():
            continue
        code = disassembly(obj)
        for address, times in per_address.items():
            insn = code.get(address)
            if insn and (found := flops_of(*insn)):
                kind, flops = found
                total[kind] += flops * times
                total["FP arithmetic instructions"] += times
                total[f"  of them {width_of(*insn)}"] += times
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("binary", type=Path, help="target/release/examples/substep_ops")
    parser.add_argument("--substeps", type=int, default=10_000, help="substeps counted")
    parser.add_argument(
        "--arg",
        dest="extra",
        action="append",
        default=[],
        help="a further argument for the example after its substep count (lane_ops: lanes, scalar)",
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        runs = []
        for substeps in (0, args.substeps):
            out = Path(tmp) / f"callgrind.{substeps}"
            envs = callgrind(args.binary, substeps, out, args.extra)
            runs.append(classify(executed(out)))
    env_substeps = args.substeps * envs
    per_substep = {k: (runs[1][k] - runs[0][k]) / env_substeps for k in runs[1]}
    totals = ["instructions (all kinds)", "FP arithmetic instructions"]
    totals += sorted(k for k in per_substep if k.startswith("  of them"))
    flops = {k: v for k, v in per_substep.items() if k not in totals}
    print(
        f"per environment-substep (difference of two runs over {args.substeps} substeps"
        f" of {envs} environment(s)):"
    )
    for kind, count in sorted(flops.items(), key=lambda kv: -kv[1]):
        print(f"  {kind:28s} {count:8.1f} flops")
    print(f"  {'total':28s} {sum(flops.values()):8.1f} flops")
    for kind in totals:
        print(f"  {kind:28s} {per_substep.get(kind, 0.0):8.1f}")


if __name__ == "__main__":
    main()
