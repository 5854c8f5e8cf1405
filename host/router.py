"""``hsa-router``: the lab's zenoh router, zenoh's own router mode through the Python package.

Targets (``hsa-target --connect ROUTER``) and hosts (``hsa-host --connect ROUTER``) connect to it;
it routes telemetry, status, events, commands and liveliness between them, so one host reaches every
rig and ``hsa-host rigs`` lists them all (host/rigs.py). Nothing here routes: zenoh does.

The session is built by the one builder (protocol/session.py: multicast scouting and gossip off,
link lease 1 s, so a hung rig's ``alive`` token goes within a second). Secured
(``--security DIR --identity NAME``, NAME a ``router`` identity of ``hsa-host pki``): mutual TLS only,
and the access control of protocol/security.py for every rig (``hsa/*``): the router enforces the
roles of the nodes connected to it (a viewer's ``arm`` stops here), and a target behind it sees only
the router's name. The listening address must be in the router's certificate (``pki issue --san``).
An endpoint beyond this machine without ``--security`` is refused (exit 2) unless ``--insecure``.

The ``zenohd`` binary instead: ``hsa-router ... --print-config > router.json5`` writes this same
configuration (JSON, which json5 reads) and exits; ``zenohd --config router.json5`` runs it (a
zenohd of the same eclipse-zenoh version as the installed Python package, README "Securing a lab").
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from hsa_rig.protocol import security
from hsa_rig.protocol.exitcodes import EPILOG, EXIT_BAD_INPUT, version
from hsa_rig.protocol.session import ZenohConfigError, add_zenoh_argument, config_from_items

READY = "hsa-router ready"  # printed once the router listens
log = logging.getLogger("hsa.router")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hsa-router", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="The lab's zenoh router (zenoh router mode): targets and hosts connect to it.")
    p.add_argument("--version", action="version", version=f"hsa-router {version()}")
    p.add_argument("--listen", required=True, action="append", metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tls/10.0.0.2:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.add_argument("--security", metavar="DIR",
                   help="secured lab network: the security directory (hsa-host pki); mutual TLS with the "
                        "--identity certificate, access control for every rig from DIR/roles.toml")
    p.add_argument("--identity", metavar="NAME",
                   help="with --security: the router's certificate (role router)")
    p.add_argument("--insecure", action="store_true",
                   help="listen beyond this machine without --security (refused otherwise, exit 2)")
    p.add_argument("--print-config", action="store_true",
                   help="print the zenoh configuration (for zenohd --config FILE) and exit")
    add_zenoh_argument(p)
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="info")
    return p


def build_config(args: argparse.Namespace):
    """The router's zenoh configuration; raises ValueError (SecurityError, ZenohConfigError) with
    the one line to print."""
    secured = args.security is not None
    if secured != (args.identity is not None):
        raise security.SecurityError("--security DIR and --identity NAME go together (the router's "
                                     "certificate in DIR)")
    refusal = security.listen_refusal(args.listen, secured, args.insecure) or \
        security.connect_refusal(args.connect, secured, args.insecure)
    if refusal is not None:
        raise security.SecurityError(refusal)
    inserts: list[tuple[str, str]] = []
    if secured:
        security.require_role(args.security, args.identity, ("router",), "hsa-router")
        inserts = security.json5_inserts(args.security, args.identity, rig=None, acl=True)
    return config_from_items(args.zenoh_config, mode="router", listen=args.listen, connect=args.connect,
                             security=inserts)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        conf = build_config(args)
    except (ValueError, ZenohConfigError) as exc:
        print(f"hsa-router: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.print_config:
        print(str(conf))
        return 0
    warning = None if args.security else security.insecure_warning([*args.listen, *args.connect])
    if warning:
        log.warning("%s", warning)
    import zenoh

    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError: the port is taken, a file is unreadable
        print(f"hsa-router: cannot listen on {', '.join(args.listen)}: {str(exc).split(' at ')[0]}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    how = f"secured as {args.identity}" if args.security else "NOT secured"
    log.info("router %s listening on %s, %s", session.info.zid(), ", ".join(args.listen), how)
    print(f"{READY} listen={','.join(args.listen)} {how}", flush=True)
    while not stop.wait(0.2):
        pass
    session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
