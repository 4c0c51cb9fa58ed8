"""Hostile ``.timestamp`` and parameter files, run in a child process under memory and CPU limits.

Each case must end quickly with the package's own error (or, for a store, open anyway): a
``RecursionError``, a ``MemoryError``, a CPU-time kill or a hang fails the test. The limits are
set by the child with ``resource.setrlimit`` after its imports: 512 MiB more address space
than it already maps, and 60 s of CPU time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

_CHILD = r"""
import json, resource, sys, time, traceback
from pathlib import Path

from rolling_bonxai.config import load_params
from rolling_bonxai.errors import RollingBonxaiError
from rolling_bonxai.storage.filesystem import FileChunkStore
from rolling_bonxai.storage.timestamp_file import parse_timestamp

def vm_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[0]) * resource.getpagesize()

extra = 512 * 2**20
resource.setrlimit(resource.RLIMIT_AS, (vm_bytes() + extra, vm_bytes() + extra))
used = int(resource.getrusage(resource.RUSAGE_SELF).ru_utime) + 1
resource.setrlimit(resource.RLIMIT_CPU, (used + 60, used + 65))

kind, folder = sys.argv[1], Path(sys.argv[2])
for path in sorted(folder.iterdir()):
    outcome = {"case": path.name}
    try:
        if kind == "params":
            load_params(path)
            outcome["result"] = "accepted"
        elif kind == "stamp":
            data = path.read_bytes()
            try:
                parse_timestamp(data, source=path.name)
                outcome["result"] = "accepted"
            except RollingBonxaiError as err:
                outcome["result"] = "own error"
                outcome["message_chars"] = len(str(err))
            # The same stamp inside a store costs that chunk's integrity check only.
            root = folder.parent / ("store-" + path.name)
            (root / "0_0_0").mkdir(parents=True)
            (root / "0_0_0" / "0_0_0.chunk").write_bytes(b"chunk bytes")
            (root / "0_0_0" / "0_0_0.timestamp").write_bytes(data)
            with FileChunkStore(root) as store:
                outcome["store_keys"] = len(store.keys())
                outcome["store_read"] = store.read((0, 0, 0), 1) == b"chunk bytes"
            continue
    except RollingBonxaiError as err:
        outcome["result"] = "own error"
        outcome["message_chars"] = len(str(err))
    except BaseException as err:
        outcome["result"] = "foreign " + type(err).__name__
    finally:
        print(json.dumps(outcome), flush=True)
"""


def _run(kind: str, folder: Path) -> dict[str, dict[str, object]]:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, kind, str(folder)],
        capture_output=True,
        text=True,
        timeout=300,  # a guard against a hang, not a performance threshold
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    outcomes = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    return {str(o["case"]): o for o in outcomes}


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def _alias_bomb(levels: int = 9) -> str:
    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    lines += [f"a{i}: &a{i} [{','.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "\n".join(lines)


_NODE = "rolling_bonxai_server_node:\n  ros__parameters:\n"

PARAMETER_FILES = {
    "nested_values": _NODE + "    frame_id: " + _nested(20_000) + "\n",
    "nested_mappings": _NODE + "".join(f"{' ' * (4 + 2 * i)}k{i}:\n" for i in range(300)),
    "alias_bomb": _alias_bomb(),
    "radius_1000": _NODE + "    rolling:\n      loading_policy:\n        neighborhood:\n"
    "          radius: 1000\n",
    "radius_sexagesimal": _NODE + "    rolling:\n      loading_policy:\n        neighborhood:\n"
    "          radius: 1:30\n",
    "chunk_size_huge": _NODE
    + "    rolling:\n      coordinate_system:\n        chunk_size: 9.3e18\n",
    "resolution_tiny": _NODE + "    occupancy:\n      resolution: 1e-300\n",
    "threads_many": _NODE + "    rolling:\n      asyncio:\n        num_load_threads: 100000\n",
    "huge_int": _NODE + "    rolling:\n      asyncio:\n        num_load_threads: " + "9" * 5000,
    "huge_file": "# " + "x" * 10_000_000,
    "many_values": _NODE + "    frame_id: [" + ",".join(["1"] * 30_000) + "]\n",
    "binary": "\x00\x01\x02",
    "tags": _NODE + "    frame_id: !!python/object/apply:os.system [true]\n",
}

STAMP_FILES = {
    "nested_10k": "creation: " + _nested(5_000),
    "nested_4k": "creation: " + _nested(2_000),
    "alias_bomb": _alias_bomb(),
    "huge_int": "creation: " + "9" * 3_000 + "\nmodified: 1\naccessed: 1\ncount: 0",
    "sexagesimal": "creation: 1:30\nmodified: 1\naccessed: 1\ncount: 0",
    "binary": "\xff\xfe\x00garbage",
    "deep_mapping": "".join(f"{' ' * i}k{i}:\n" for i in range(60)),
    "flow_mapping": "{creation: 1, modified: 2, accessed: 3, count: 4}",
}


@pytest.mark.parametrize(("kind", "files"), [("params", PARAMETER_FILES), ("stamp", STAMP_FILES)])
def test_hostile_files_get_the_packages_error_within_limits(
    tmp_path: Path, kind: str, files: dict[str, str]
) -> None:
    folder = tmp_path / "cases"
    folder.mkdir()
    for name, text in files.items():
        (folder / name).write_bytes(text.encode("utf-8", "surrogateescape"))
    outcomes = _run(kind, folder)
    assert set(outcomes) == set(files)
    for name, outcome in outcomes.items():
        if kind == "stamp":
            # Readable or not, the stamp never costs the store.
            assert outcome["store_keys"] == 1 and outcome["store_read"] is True, outcome
            if name == "flow_mapping":
                assert outcome["result"] == "accepted", outcome
                continue
        assert outcome["result"] == "own error", outcome
        assert int(str(outcome["message_chars"])) < 1000, outcome  # values are not echoed
