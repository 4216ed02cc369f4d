"""One-line mutations of the code, each of which some test must catch (issue 14's review):
`python -m tests.mutation.run [NAME ...]` applies each mutant in turn, runs the tests it names,
restores the file, and prints CAUGHT or SURVIVED. It exits non-zero when a mutant survives.

Not part of the default suite (each mutant reruns its tests, exports included: about 15 minutes
on 2 cores); docs/RESULTS.md, "Tests that catch what matters", has the last run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
MUTANTS = Path(__file__).with_name("mutants.json")


def run(names: list[str]) -> int:
    mutants = json.loads(MUTANTS.read_text())
    unknown = set(names) - {m["name"] for m in mutants}
    if unknown:
        print(f"unknown mutants: {sorted(unknown)}", file=sys.stderr)
        return 2
    survived = 0
    for m in mutants:
        if names and m["name"] not in names:
            continue
        path = REPO / m["file"]
        source = path.read_text()
        if source.count(m["old"]) != 1:
            print(f"STALE    {m['name']}: the line to mutate is not in {m['file']} exactly once")
            survived += 1
            continue
        path.write_text(source.replace(m["old"], m["new"]))
        try:
            r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-m", "",
                                *m["tests"].split()], cwd=REPO, capture_output=True, text=True, timeout=1800)
        finally:
            path.write_text(source)
        caught = r.returncode != 0
        survived += not caught
        print(f"{'CAUGHT  ' if caught else 'SURVIVED'} {m['name']}  ({m['tests']})", flush=True)
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
