#!/usr/bin/env python3
"""Soak the CAN integration tests: run tests/integration/test_can_e2e.py and test_can_cycle.py
(``-k udp``: python-can's udp_multicast in a private namespace) N consecutive times (default 20),
stopping at the first failure, which is printed (test id, message, and where the whole output is
kept), with the pass count. Issue 8 point 5 asks for 20 consecutive passes.

Each round is one ``pytest -x`` process with ``HSA_REQUIRE_CAN=1`` (an unavailable udp_multicast path
is a failure, not a skip) and a JUnit XML report; a round passes only if every selected test ran and
passed (none skipped, at least one selected). A test takes an attempt again only within its first
tries or on evidence of a VM stall (tests/canenv.py ``Retries``), and says so in a ``CAN-RETRY:``
line of its captured output, which the report keeps: each round lists the tests that took
attempts again and how many, and the summary counts them over the soak. Each round is bounded by
``--round-timeout`` (default 600 s), the whole soak by N rounds.

    sudo .venv/bin/python bench/can_soak.py [-n 20] [--round-timeout 600] [--keep DIR] [-- PYTEST_ARGS]

Needs root (network namespaces). Exit 0 when all N rounds passed, 1 at the first failed round, 2 when
the tests cannot be started.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TESTS = ["tests/integration/test_can_e2e.py", "tests/integration/test_can_cycle.py"]


RETRY_MARK = "CAN-RETRY:"  # tests/canenv.py RETRY_MARK
# the report keeps the captured output of every test, passed ones included
JUNIT_OPTS = ["-o", "junit_logging=system-out", "-o", "junit_log_passing_tests=true"]


def summarize(xml_path: Path) -> tuple[dict, list[tuple[str, str, str]], dict[str, int]]:
    """Counts, the failed/errored/skipped cases (id, kind, message) of a JUnit XML report, and per
    case the attempts it took again (RETRY_MARK lines in its captured output)."""
    root = ET.parse(xml_path).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    counts = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
    bad: list[tuple[str, str, str]] = []
    retried: dict[str, int] = {}
    for s in suites:
        for k in counts:
            counts[k] += int(s.get(k, 0))
        for case in s.iter("testcase"):
            cid = f"{case.get('classname', '')}::{case.get('name', '')}"
            for kind in ("failure", "error", "skipped"):
                el = case.find(kind)
                if el is not None:
                    msg = (el.get("message") or el.text or "").strip()
                    bad.append((cid, kind, msg))
            out = "".join(el.text or "" for el in case.iter("system-out"))
            n = sum(1 for line in out.splitlines() if line.startswith(RETRY_MARK))
            if n:
                retried[cid] = n
    return counts, bad, retried


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-n", "--rounds", type=int, default=20, help="consecutive rounds (default 20)")
    ap.add_argument("--round-timeout", type=float, default=600.0, help="seconds per round (default 600)")
    ap.add_argument("--keep", metavar="DIR", help="keep every round's output and XML in DIR")
    ap.add_argument("-k", dest="select", default="udp", help="pytest -k expression (default udp)")
    ap.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    a = ap.parse_args(argv)
    if a.rounds < 1 or not (a.round_timeout > 0):
        ap.error("--rounds must be >= 1 and --round-timeout > 0")
    out_dir = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="can-soak-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    pytest = Path(sys.executable).parent / "pytest"
    env = dict(os.environ, HSA_REQUIRE_CAN="1")
    passed = total_retried = rounds_retried = 0
    t_all = time.monotonic()
    for k in range(1, a.rounds + 1):
        xml = out_dir / f"round-{k}.xml"
        log = out_dir / f"round-{k}.log"
        cmd = [str(pytest), "-q", "-x", "-rfEs", "-k", a.select, f"--junitxml={xml}", *JUNIT_OPTS, *TESTS,
               *a.pytest_args]
        t0 = time.monotonic()
        try:
            p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                               timeout=a.round_timeout)
            rc, text = p.returncode, p.stdout + p.stderr
        except subprocess.TimeoutExpired as exc:
            rc, text = None, f"{exc.stdout or ''}{exc.stderr or ''}"
            if isinstance(text, bytes):
                text = text.decode(errors="replace")
        log.write_text(text)
        dt = time.monotonic() - t0
        if rc is None:
            print(f"round {k}: TIMEOUT after {a.round_timeout:g} s; output: {log}")
            break
        if not xml.exists():
            print(f"round {k}: pytest exit {rc} without a report: {text.strip()[-1500:]}")
            return 2 if passed == 0 else 1
        counts, bad, retried = summarize(xml)
        n_retried = sum(retried.values())
        total_retried += n_retried
        rounds_retried += bool(n_retried)
        again = ("; attempts taken again: " + ", ".join(f"{cid.rsplit('::', 1)[-1]} {n}"
                                                        for cid, n in retried.items())) if retried else ""
        if rc == 0 and counts["tests"] > 0 and not bad:
            passed += 1
            print(f"round {k}: {counts['tests']} passed in {dt:.0f} s{again}", flush=True)
            continue
        print(f"round {k}: FAILED (pytest exit {rc}, {counts}) after {dt:.0f} s{again}")
        if counts["tests"] == 0:
            print(f"  no test selected by -k {a.select!r}")
        for cid, kind, msg in bad:
            print(f"  {kind}: {cid}\n    {msg[:2000]}")
        print(f"  whole output: {log}")
        break
    print(f"can_soak: {passed} of {a.rounds} consecutive rounds passed ({time.monotonic() - t_all:.0f} s; "
          f"outputs in {out_dir}); {total_retried} attempt(s) taken again (Retries: within a test's "
          f"first tries or on evidence of a stall), in {rounds_retried} round(s)")
    return 0 if passed == a.rounds else 1


if __name__ == "__main__":
    sys.exit(main())
