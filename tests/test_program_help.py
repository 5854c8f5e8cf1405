"""The four programs share one exit-status table (protocol/exitcodes.py) at the end of every
``--help`` and answer ``--version`` with the installed version."""

from __future__ import annotations

import pytest
from hsa_rig.drivers.can.emulator import _build_parser as emulator_parser
from hsa_rig.host.cli import build_parser as host_parser
from hsa_rig.host.router import _parser as router_parser
from hsa_rig.protocol.exitcodes import EXIT_CODES, version
from hsa_rig.target.daemon import _parser as target_parser

PARSERS = {"hsa-host": host_parser, "hsa-target": target_parser, "hsa-router": router_parser,
           "hsa-rig-emulator": emulator_parser}


@pytest.mark.parametrize("prog", list(PARSERS))
def test_help_ends_with_the_one_exit_table_and_version_answers(prog, capsys):
    with pytest.raises(SystemExit) as exc:
        PARSERS[prog]().parse_args(["--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and "exit status:" in out
    for code, text in EXIT_CODES.items():
        assert f"  {code}  {text.split()[0]}" in out, (prog, code)
    with pytest.raises(SystemExit) as exc:
        PARSERS[prog]().parse_args(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"{prog} {version()}"
