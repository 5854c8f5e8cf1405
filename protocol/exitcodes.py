"""One exit-status table for the programs (``hsa-host``, ``hsa-target``, ``hsa-router``,
``hsa-rig-emulator``), printed at the end of every ``--help``; and the installed version for
``--version``. No I/O."""

from __future__ import annotations

import textwrap

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_UNREACHABLE, EXIT_REFUSED = 0, 1, 2, 3, 4
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a program Ctrl-C ended
EXIT_CODES: dict[int, str] = {
    EXIT_OK: "ok",
    EXIT_FAILED: "the run ended badly or the rig faulted (the fault and its detail are printed; for "
                 "hsa-target: its real-time process died, loop_died); also a feature whose host extra is "
                 "not installed",
    EXIT_BAD_INPUT: "bad input or infeasible: usage, a file, a value, a preset name, a trajectory the rig "
                    "cannot follow (whichever side finds it)",
    EXIT_UNREACHABLE: "target unreachable or no reply within --timeout",
    EXIT_REFUSED: "refused by the target in its state or for this operator (its code and message printed)",
    EXIT_INTERRUPTED: "hsa-host: ended by Ctrl-C before its end (what it left the rig in and what it "
                      "recorded is printed); an open-ended record or monitor ends with 0",
}
EPILOG = "exit status:\n" + "\n".join(textwrap.fill(v, 96, initial_indent=f"  {k}  ",
                                                   subsequent_indent="     ") for k, v in EXIT_CODES.items())


def version() -> str:
    """The installed hsa-rig distribution's version."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as _v

    try:
        return _v("hsa-rig")
    except PackageNotFoundError:
        return "unknown (not installed)"
