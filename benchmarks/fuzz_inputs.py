"""Fuzz the three untrusted inputs: ``.timestamp`` files, parameter files and chunk files.

Each family runs in a child process limited with ``resource.setrlimit`` (address space: what
it maps after its imports + 512 MiB; CPU time: 600 s) and a per-case alarm of 5 s. The parent
counts, per family:

* ``own``: the package's own error (a ``RollingBonxaiError``), the expected outcome for junk;
* ``accepted``: the input parsed (the mutation left it valid);
* ``foreign``: any other exception (by type), which should be 0;
* ``crashes``: the child died (signal or non-zero exit) on a case; the run goes on after it;
* ``hangs``: a case that hit the 5 s alarm;
* the child's peak resident memory (``ru_maxrss``) and how much the cases added to it.

Usage::

    .venv/bin/python benchmarks/fuzz_inputs.py                 # 5k stamps, 5k params, 20k chunks
    .venv/bin/python benchmarks/fuzz_inputs.py --scale 0.1     # a tenth of each, for a quick look
    .venv/bin/python benchmarks/fuzz_inputs.py --families chunks --seed 3

Mutations are deterministic for a seed: byte flips, insertions, deletions, truncations and
splices of a valid file, plus hostile tokens (deep nesting, aliases, YAML 1.1 scalars, huge
numbers, NUL bytes) for the two YAML formats and bad header fields, root counts and masks
for chunk files.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

_FAMILIES = {"stamps": 5_000, "params": 5_000, "chunks": 20_000}

_HOSTILE_TOKENS = [
    "1:30",
    "0x1F",
    "0o17",
    "017",
    "1_000",
    "1e400",
    "-1e400",
    ".nan",
    ".inf",
    "~",
    "",
    "yes",
    "2001-12-14",
    "9" * 400,
    "-" + "9" * 40,
    "&a x",
    "*a",
    "!!python/object/apply:os.system [true]",
    "!!int '1:30'",
    "[" * 300,
    "{" * 300,
    "]" * 10,
    "<<: {a: 1}",
    "'unterminated",
    '"\\x00"',
    "\x00",
    "\t",
    "? [1]",
    "- - - -",
    "%YAML 1.1",
    "--- !!map",
    "|",
    ">",
    "1.0e+308",
    "4294967296",
    "-9223372036854775809",
    "18446744073709551616",
]

_CHILD = r"""
import json, random, resource, signal, sys, time
sys.setrecursionlimit(10_000)
family, seed, start, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
sys.path.insert(0, sys.argv[5])
from fuzz_inputs import make_case
from rolling_bonxai.errors import RollingBonxaiError
from rolling_bonxai.config import load_params
from rolling_bonxai.grid.bonxai_format import decode_cells
from rolling_bonxai.storage.timestamp_file import parse_timestamp
import tempfile, os
from pathlib import Path

tmp = Path(tempfile.mkdtemp(prefix="rb-fuzz-"))
param_file = tmp / "params.yaml"

def vm_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[0]) * resource.getpagesize()

limit = vm_bytes() + 512 * 2**20
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
resource.setrlimit(resource.RLIMIT_CPU, (600, 610))

class Hang(BaseException):
    pass

def on_alarm(signum, frame):
    raise Hang()

signal.signal(signal.SIGALRM, on_alarm)
rss_start = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"rss_start_kb": rss_start}), flush=True)
for index in range(start, start + count):
    data = make_case(family, seed, index)
    outcome = "accepted"
    signal.setitimer(signal.ITIMER_REAL, 5.0)
    try:
        if family == "stamps":
            parse_timestamp(data, source="fuzz.timestamp")
        elif family == "params":
            param_file.write_bytes(data)
            load_params(param_file)
        else:
            decode_cells(data, source="fuzz.chunk")
    except Hang:
        outcome = "hang"
    except RollingBonxaiError:
        outcome = "own"
    except BaseException as err:
        outcome = "foreign:" + type(err).__name__
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
    print(json.dumps({"i": index, "o": outcome}), flush=True)
print(json.dumps({"rss_end_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}), flush=True)
import shutil
shutil.rmtree(tmp, ignore_errors=True)
"""


def _mutate_bytes(rng: random.Random, data: bytes, tokens: list[bytes]) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(7)
        pos = rng.randrange(len(buf) + 1) if buf else 0
        if op == 0 and buf:  # flip a bit
            i = rng.randrange(len(buf))
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and tokens:  # insert a hostile token
            buf[pos:pos] = rng.choice(tokens)
        elif op == 2 and buf:  # delete a run
            del buf[pos : pos + rng.randint(1, 16)]
        elif op == 3:  # truncate
            del buf[pos:]
        elif op == 4 and buf:  # duplicate a run (splice)
            a = rng.randrange(len(buf))
            buf[pos:pos] = buf[a : a + rng.randint(1, 64)]
        elif op == 5:  # random bytes
            buf[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif op == 6 and buf:  # overwrite a byte with an extreme value
            buf[rng.randrange(len(buf))] = rng.choice([0x00, 0xFF, 0x7F, 0x80])
    return bytes(buf)


def _stamp_seed() -> bytes:
    from rolling_bonxai.chunks.timestamp import ChunkTimestamp
    from rolling_bonxai.storage.timestamp_file import ChunkIntegrity, format_timestamp

    stamp = ChunkTimestamp(1_797_130_007_221_912_289, 1_797_130_007_221_912_290, 1, 3)
    return format_timestamp(stamp, ChunkIntegrity(256, 0xDEADBEEF, 64, 12345))


def _params_seed() -> bytes:
    from rolling_bonxai.config import dump_params

    return dump_params().encode()


def _chunk_seed(rng: random.Random) -> bytes:
    import numpy as np

    from rolling_bonxai.grid.bonxai_format import encode_cells

    n = rng.randint(0, 300)
    voxels = np.array(
        [[rng.randint(-70, 70) for _ in range(3)] for _ in range(n)], dtype=np.int32
    ).reshape(-1, 3)
    voxels = np.unique(voxels, axis=0)
    logodds = np.array([rng.randint(-(2**31), 2**31 - 1) for _ in range(len(voxels))], np.int32)
    return encode_cells(voxels, logodds, rng.choice([0.05, 0.1, 0.2]))


_SEEDS: dict[str, bytes] = {}


def make_case(family: str, seed: int, index: int) -> bytes:
    """The ``index``-th fuzz input of ``family`` for ``seed`` (deterministic)."""
    rng = random.Random(f"{family}-{seed}-{index}")
    tokens = [t.encode("utf-8", "surrogateescape") for t in _HOSTILE_TOKENS]
    if family == "chunks":
        base = _chunk_seed(rng)
        header_tokens = [b"1_0", b"1e-320", b"nan", b"-0.1", b" ", b"\n", b",", b">", b"("]
        mutated = _mutate_bytes(rng, base, [*header_tokens, b"\xff" * 8, b"\x00" * 8])
        if rng.random() < 0.2 and len(mutated) > 64:  # a huge root count
            nl = mutated.find(b"\n") + 1
            count = rng.choice([2**32 - 1, 2**31, 10**6, 1]).to_bytes(4, "little")
            mutated = mutated[:nl] + count + mutated[nl + 4 :]
        return mutated
    if family not in _SEEDS:
        _SEEDS[family] = _stamp_seed() if family == "stamps" else _params_seed()
    base = _SEEDS[family]
    if rng.random() < 0.1:  # whole hostile documents
        return rng.choice(
            [
                b"creation: " + b"[" * rng.randint(1, 6000) + b"]" * rng.randint(0, 6000),
                b"a: &a [1,1,1,1,1,1,1,1]\n"
                + b"\n".join(b"b%d: &b%d [*a,*a,*a,*a,*a,*a,*a,*a]" % (i, i) for i in range(8)),
                b"- " * rng.randint(1, 5000) + b"1",
                bytes(rng.randrange(256) for _ in range(rng.randint(0, 5000))),
            ]
        )
    lines = base.split(b"\n")
    for _ in range(rng.randint(0, 3)):  # replace values with hostile scalars
        i = rng.randrange(len(lines))
        key, sep, _value = lines[i].partition(b":")
        if sep:
            lines[i] = key + b": " + rng.choice(tokens)
    if rng.random() < 0.2:  # re-indent a line
        i = rng.randrange(len(lines))
        lines[i] = b" " * rng.randint(0, 12) + lines[i].lstrip()
    return (
        _mutate_bytes(rng, b"\n".join(lines), tokens) if rng.random() < 0.7 else b"\n".join(lines)
    )


@dataclass
class FamilyResult:
    """Counts for one input family."""

    family: str
    cases: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)
    crashes: list[int] = field(default_factory=list)
    rss_start_kb: int = 0
    rss_peak_kb: int = 0
    seconds: float = 0.0


def run_family(family: str, count: int, seed: int) -> FamilyResult:
    """Run ``count`` cases of ``family`` in limited children, restarting after a crash."""
    result = FamilyResult(family)
    here = str(Path(__file__).resolve().parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([here, *sys.path])}
    started = time.perf_counter()
    start = 0
    while start < count:
        proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, family, str(seed), str(start), str(count - start), here],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        assert proc.stdout is not None
        last = start - 1
        for line in proc.stdout:
            doc = json.loads(line)
            if "rss_start_kb" in doc:
                result.rss_start_kb = max(result.rss_start_kb, int(doc["rss_start_kb"]))
            elif "rss_end_kb" in doc:
                result.rss_peak_kb = max(result.rss_peak_kb, int(doc["rss_end_kb"]))
            else:
                last = int(doc["i"])
                result.outcomes[str(doc["o"])] += 1
                result.cases += 1
        proc.wait()
        proc.stdout.close()
        if proc.returncode == 0:
            break
        result.crashes.append(last + 1)  # the case it died on
        result.cases += 1
        start = last + 2
    result.seconds = time.perf_counter() - started
    return result


def _report(results: list[FamilyResult], seed: int) -> str:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import machine_info

    info = machine_info()
    lines = [
        f"fuzz_inputs.py seed {seed} on {info.get('cpu', '?')} "
        f"({info.get('cores', info.get('logical_cores', '?'))} cores), "
        f"Python {sys.version.split()[0]}",
        "",
        "| family | cases | own errors | accepted | foreign exceptions | crashes | hangs "
        "| peak RSS MiB (after imports) | s |",
        "|---|---:|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in results:
        foreign = {k.split(":", 1)[1]: v for k, v in r.outcomes.items() if k.startswith("foreign")}
        foreign_text = ", ".join(f"{k} {v}" for k, v in sorted(foreign.items())) or "0"
        lines.append(
            f"| {r.family} | {r.cases} | {r.outcomes['own']} | {r.outcomes['accepted']} "
            f"| {foreign_text} | {len(r.crashes)} | {r.outcomes['hang']} "
            f"| {r.rss_peak_kb / 1024:.0f} ({r.rss_start_kb / 1024:.0f}) | {r.seconds:.0f} |"
        )
    return "\n".join(lines)


def main() -> int:
    """Command line entry point; prints a Markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--families", default=",".join(_FAMILIES))
    parser.add_argument("--scale", type=float, default=1.0, help="fraction of the case counts")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    results = []
    for family in args.families.split(","):
        count = max(1, round(_FAMILIES[family] * args.scale))
        results.append(run_family(family, count, args.seed))
    print(_report(results, args.seed))
    bad = sum(
        len(r.crashes) + r.outcomes["hang"] + sum(v for k, v in r.outcomes.items() if ":" in k)
        for r in results
    )
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
