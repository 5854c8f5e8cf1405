"""``hsa-host pki``: a small certificate authority for one lab's zenoh network.

``pki init DIR`` makes the CA (``ca.crt``, ``ca.key``); ``pki issue DIR NAME --role ROLE`` issues
``NAME.crt`` / ``NAME.key`` and records the role in ``DIR/roles.toml`` (read by
protocol/security.py); ``pki list DIR`` shows them. Keys are ECDSA P-256, certificates X.509 v3
(zenoh's TLS, rustls, refuses v1) with both server and client authentication, since every node
both listens and connects with mutual TLS.

Subject alternative names: ``DNS:NAME`` always; a ``target`` or ``router`` certificate also gets
``DNS:localhost`` and ``IP:127.0.0.1``, because a node connecting to ``tls/HOST:PORT`` checks HOST
against the listener's certificate (zenoh's ``verify_name_on_connect``); ``--san DNS:x`` or
``--san IP:a.b.c.d`` adds the lab address a listener is reached at.

Private keys are written once, mode 0600, inside DIR, and never copied or printed. The CA key is
only needed to issue: keep it elsewhere (``pki init DIR --ca-key /media/usb/ca.key``, or move
``DIR/ca.key`` off after issuing) and pass ``--ca-key PATH`` to later ``issue`` calls. The nodes need
only ``ca.crt``, their own pair and roles.toml (a target builds its access control from it).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import ipaddress
import os
import re
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from hsa_rig.protocol.security import (
    CA_CERT,
    CA_KEY,
    ROLES,
    ROLES_FILE,
    SecurityError,
    cert_path,
    check_name,
    key_path,
    load_roles,
)

if TYPE_CHECKING:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

CA_DAYS = 3650
LEAF_DAYS = 825
_LOOPBACK_SANS = ("DNS:localhost", "IP:127.0.0.1")
_ROLES_HEADER = ("# hsa-rig identities: certificate common name -> role (written by 'hsa-host pki issue';\n"
                 "# read by protocol/security.py). Roles: target, operator, viewer, router.\n")


@dataclass(frozen=True)
class Identity:
    name: str
    role: str
    cert: Path
    key: Path | None  # None: the key file is not in the directory
    serial: int
    not_after: dt.datetime
    sans: tuple[str, ...]
    fingerprint: str  # SHA-256 of the DER certificate, hex


def _crypto() -> tuple:
    """The ``cryptography`` parts used here, imported on first use: at module level they would add
    about 90 ms to every hsa-host start (this module registers the CLI's pki commands). It comes with
    the ``host`` extra (host/extras.py); a rig PC only needs the files pki writes, not the package."""
    from hsa_rig.host import extras

    extras.require("cryptography", "issuing certificates")
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(microsecond=0)


def _write_private(path: Path, data: bytes) -> None:
    """Write a new file readable by its owner only (created 0600, never widened)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # a umask cannot widen O_CREAT's mode, but make the intent explicit


def _write_public(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def parse_san(text: str) -> x509.GeneralName:
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    """``DNS:name`` or ``IP:address`` as a subject alternative name; raises SecurityError."""
    kind, _, value = str(text).partition(":")
    if kind.upper() == "DNS":
        return x509.DNSName(check_name(value))
    if kind.upper() == "IP":
        try:
            return x509.IPAddress(ipaddress.ip_address(value))
        except ValueError:
            raise SecurityError(f"--san {text!r}: not an IP address") from None
    raise SecurityError(f"--san {text!r}: use DNS:NAME or IP:ADDRESS")


def init_ca(directory: str | Path, name: str = "hsa-rig-lab-ca", ca_key: str | Path | None = None,
            days: int = CA_DAYS) -> Path:
    """Make a CA in ``directory`` (created 0700): ``ca.crt``, the key ``ca.key`` (or at ``ca_key``,
    e.g. removable media) and an empty roles.toml. Refuses a directory that already has a CA."""
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()  # a missing package: before any file
    d = Path(directory)
    keyfile = Path(ca_key) if ca_key is not None else d / CA_KEY
    check_name(name)
    if not days > 0:
        raise SecurityError(f"--days {days}: must be positive")
    for p in (d / CA_CERT, keyfile, d / ROLES_FILE):
        if p.exists():
            raise SecurityError(f"{p} exists: {d} already holds a CA (nothing changed)")
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _now()
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         key_cert_sign=True, crl_sign=True, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    _write_private(keyfile, _key_pem(key))
    _write_public(d / CA_CERT, cert.public_bytes(serialization.Encoding.PEM))
    _write_public(d / ROLES_FILE, _ROLES_HEADER.encode())
    return d / CA_CERT


def _load_ca(directory: Path, ca_key: str | Path | None):
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    keyfile = Path(ca_key) if ca_key is not None else directory / CA_KEY
    try:
        ca_cert = x509.load_pem_x509_certificate((directory / CA_CERT).read_bytes())
    except FileNotFoundError:
        raise SecurityError(f"{directory / CA_CERT}: no CA here (make one with 'hsa-host pki init')") \
            from None
    try:
        key = serialization.load_pem_private_key(keyfile.read_bytes(), password=None)
    except FileNotFoundError:
        raise SecurityError(f"{keyfile}: no CA key (kept elsewhere? pass --ca-key PATH)") from None
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"{keyfile}: not a PEM private key ({exc})") from None
    if key.public_key() != ca_cert.public_key():
        raise SecurityError(f"{keyfile}: not the key of {directory / CA_CERT}")
    return ca_cert, key


def issue(directory: str | Path, name: str, role: str, ca_key: str | Path | None = None,
          sans: list[str] | tuple[str, ...] = (), rig: str | None = None, days: int = LEAF_DAYS,
          replace: bool = False) -> Identity:
    """Issue ``NAME.crt`` / ``NAME.key`` (0600) signed by the directory's CA and record
    ``[identities."NAME"] role = ROLE`` (and ``rig``, the rig a target serves when it is not NAME) in
    roles.toml. Refuses an existing name, an unknown role, a bad SAN; nothing is written then.

    ``replace``: re-issue an existing NAME (expired, or its key exposed) with a new key: its key,
    certificate and roles.toml entry are replaced (each file by a rename, so none is left half
    written). Its SANs and ``rig`` stay as they were unless given (a listener's address SAN lost
    would fail every host's name check). The old certificate stays valid for the CA until it
    expires (there is no revocation list): a lab that must shut a stolen key out makes a new CA
    (:func:`init_ca`)."""
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    d = Path(directory)
    check_name(name)
    if role not in ROLES:
        raise SecurityError(f"--role {role!r}: use one of {', '.join(ROLES)}")
    if rig is not None and role != "target":
        raise SecurityError("--rig is for a target identity only")
    if rig is not None:
        from hsa_rig.protocol.keys import check_id
        try:
            check_id(rig)
        except ValueError as exc:
            raise SecurityError(str(exc)) from None
    if not days > 0:
        raise SecurityError(f"--days {days}: must be positive")
    roles = load_roles(d)
    roles_text = None
    if replace:
        if name not in roles:
            raise SecurityError(f"identity {name!r} is not in {d / ROLES_FILE}: nothing to replace "
                                "(issue it without --replace; nothing changed)")
        roles_text = _without_entry(d / ROLES_FILE, name)
        if not sans:
            try:
                sans = _identity(d, name, role).sans
            except Exception:  # noqa: BLE001 - an unreadable old certificate: the defaults
                sans = ()
        if rig is None and role == "target" and isinstance(roles[name].get("rig"), str):
            rig = roles[name]["rig"]
    elif name in roles or cert_path(d, name).exists() or key_path(d, name).exists():
        raise SecurityError(f"identity {name!r} exists in {d} (--replace re-issues it; nothing changed)")
    san_texts = [f"DNS:{name}", *(_LOOPBACK_SANS if role in ("target", "router") else ()), *sans]
    general = []
    for t in dict.fromkeys(san_texts):
        general.append(parse_san(t))
    ca_cert, ca_priv = _load_ca(d, ca_key)
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    not_after = min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         key_cert_sign=False, crl_sign=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH,
                                                  EKU.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(general), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(aki, critical=False)
            .sign(ca_priv, hashes.SHA256()))
    entry = f'\n[identities."{name}"]\nrole = "{role}"\n'
    if rig is not None:
        entry += f'rig = "{rig}"\n'
    stamp = not_after.isoformat().replace("+00:00", "Z")
    entry += f'serial = "{cert.serial_number:x}"\nnot_after = {stamp}\n'
    pem = cert.public_bytes(serialization.Encoding.PEM)
    if roles_text is None:
        _write_private(key_path(d, name), _key_pem(key))
        _write_public(cert_path(d, name), pem)
        with open(d / ROLES_FILE, "a") as f:
            f.write(entry)
        return _identity(d, name, role)
    # re-issued: every file written beside its old one first, then renamed over it
    mode = stat.S_IMODE((d / ROLES_FILE).stat().st_mode)
    staged = [(d / f".{name}.key.new", key_path(d, name), _write_private, _key_pem(key)),
              (d / f".{name}.crt.new", cert_path(d, name), _write_public, pem),
              (d / f".{ROLES_FILE}.new", d / ROLES_FILE, _write_public, (roles_text + entry).encode())]
    try:
        for tmp, _, write, data in staged:
            tmp.unlink(missing_ok=True)  # a leftover of an interrupted re-issue
            write(tmp, data)
        os.chmod(staged[-1][0], mode)  # roles.toml keeps its mode
    except BaseException:
        for tmp, *_ in staged:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, final, *_ in staged:
        os.replace(tmp, final)
    return _identity(d, name, role)


def _without_entry(path: Path, name: str) -> str:
    """roles.toml's text without the ``[identities.NAME]`` table (header to the next table), checked
    by reading both: every other entry the same. SecurityError if it cannot be cut out that way (an
    entry written in another TOML form: edit the file by hand)."""
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    head = re.compile(r"\s*\[\s*identities\s*\.\s*(?:NAME|\"NAME\"|'NAME')\s*\]\s*(?:#.*)?$"
                      .replace("NAME", re.escape(name)))
    starts = [i for i, ln in enumerate(lines) if head.match(ln)]
    out = None
    if len(starts) == 1:
        i = starts[0]
        j = next((k for k in range(i + 1, len(lines)) if lines[k].lstrip().startswith("[")), len(lines))
        while j < len(lines) and j - 1 > i and lines[j - 1].lstrip().startswith("#"):
            j -= 1  # a comment right above the next table is that table's
        while i > 0 and not lines[i - 1].strip():  # the blank line the entry was appended with
            i -= 1
        out = "".join(lines[:i] + lines[j:])
        try:
            before, after = tomllib.loads(text), tomllib.loads(out)
        except tomllib.TOMLDecodeError:
            out = None
        else:
            before.get("identities", {}).pop(name, None)
            if after != before:
                out = None
    if out is None:
        raise SecurityError(f"{path}: cannot take [identities.{name}] out by itself (edit the file by "
                            "hand; nothing changed)")
    return out if out.endswith("\n") or not out else out + "\n"


def _identity(d: Path, name: str, role: str) -> Identity:
    x509, hashes, serialization, ec, EKU, NameOID = _crypto()
    path = cert_path(d, name)
    cert = x509.load_pem_x509_certificate(path.read_bytes())
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        sans = tuple([f"DNS:{v}" for v in san.get_values_for_type(x509.DNSName)]
                     + [f"IP:{v}" for v in san.get_values_for_type(x509.IPAddress)])
    except x509.ExtensionNotFound:
        sans = ()
    kp = key_path(d, name)
    return Identity(name=name, role=role, cert=path, key=kp if kp.exists() else None,
                    serial=cert.serial_number, not_after=cert.not_valid_after_utc, sans=sans,
                    fingerprint=cert.fingerprint(hashes.SHA256()).hex())


def list_identities(directory: str | Path) -> list[Identity]:
    """Every identity of roles.toml with its certificate's details (sorted by name)."""
    d = Path(directory)
    out = []
    for name, entry in sorted(load_roles(d).items()):
        if not cert_path(d, name).is_file():
            raise SecurityError(f"identity {name!r}: {cert_path(d, name)} is missing")
        out.append(_identity(d, name, str(entry["role"])))
    return out


# --- command line (hsa-host pki ...) ---------------------------------------------------------------


def register(sub: argparse._SubParsersAction, epilog: str = "") -> None:
    """Add ``pki init|issue|list`` to hsa-host's subcommands; ``epilog`` ends each help."""
    raw = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("pki", help="certificates and roles for a secured lab network (mutual TLS)",
                       description="A CA for the lab's zenoh network: init, issue a certificate per "
                                   "target, operator and viewer, list them.",
                       epilog=epilog, formatter_class=raw)
    ps = p.add_subparsers(dest="pki_command", required=True, metavar="ACTION")
    q = ps.add_parser("init", help="make a CA in DIR (ca.crt, ca.key, roles.toml)", epilog=epilog,
                      formatter_class=raw)
    q.add_argument("dir", metavar="DIR")
    q.add_argument("--ca-key", metavar="PATH", help="write the CA key here instead of DIR/ca.key")
    q.add_argument("--name", default="hsa-rig-lab-ca", help="the CA's common name")
    q.add_argument("--days", type=int, default=CA_DAYS, help=f"validity in days (default {CA_DAYS})")
    q.set_defaults(func=_cmd_init)
    q = ps.add_parser("issue", help="issue NAME.crt / NAME.key and record its role in DIR/roles.toml",
                      epilog=epilog, formatter_class=raw)
    q.add_argument("dir", metavar="DIR")
    q.add_argument("name", metavar="NAME", help="certificate common name (the identity)")
    q.add_argument("--role", required=True, choices=ROLES)
    q.add_argument("--ca-key", metavar="PATH", help="the CA key, when it is kept outside DIR")
    q.add_argument("--san", action="append", default=[], metavar="DNS:NAME|IP:ADDR",
                   help="another subject alternative name (the address a listener is reached at)")
    q.add_argument("--rig", metavar="ID", help="target only: the rig id it serves (default NAME)")
    q.add_argument("--days", type=int, default=LEAF_DAYS, help=f"validity in days (default {LEAF_DAYS})")
    q.add_argument("--replace", action="store_true",
                   help="re-issue an existing NAME with a new key (its files and roles.toml entry are "
                        "replaced; the old certificate stays valid for this CA until it expires)")
    q.set_defaults(func=_cmd_issue)
    q = ps.add_parser("list", help="the identities of DIR with role, expiry and names", epilog=epilog,
                      formatter_class=raw)
    q.add_argument("dir", metavar="DIR")
    q.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                           help="print JSON on stdout (also before the command: hsa-host --json ...)")
    q.set_defaults(func=_cmd_list)


def _cmd_init(args) -> int:
    path = init_ca(args.dir, name=args.name, ca_key=args.ca_key, days=args.days)
    key = args.ca_key or str(Path(args.dir) / CA_KEY)
    print(f"CA {path} (key {key}, keep it offline once the identities are issued)")
    return 0


def _cmd_issue(args) -> int:
    old = None
    if args.replace:
        with contextlib.suppress(Exception):  # an unreadable old certificate is replaced all the same
            old = _identity(Path(args.dir), args.name, "")
    ident = issue(args.dir, args.name, args.role, ca_key=args.ca_key, sans=args.san, rig=args.rig,
                  days=args.days, replace=args.replace)
    print(f"{ident.name} ({ident.role}): {ident.cert}, key {ident.key} (0600); SAN {', '.join(ident.sans)}; "
          f"valid until {ident.not_after:%Y-%m-%d}")
    if old is not None:
        print(f"replaced serial {old.serial:x}: it stays valid for this CA until {old.not_after:%Y-%m-%d} "
              "(no revocation list); to shut it out sooner, make a new CA and issue every identity again")
        if set(old.sans) != set(ident.sans):
            print(f"SAN was {', '.join(old.sans)}")
    return 0


def _cmd_list(args) -> int:
    rows = list_identities(args.dir)
    if args.json:
        from hsa_rig.host.cliutil import print_json

        print_json([{"name": i.name, "role": i.role, "cert": str(i.cert),
                     "key": str(i.key) if i.key else None, "serial": f"{i.serial:x}",
                     "not_after": i.not_after.isoformat(), "sans": list(i.sans),
                     "sha256": i.fingerprint} for i in rows])
        return 0
    if not rows:
        print(f"no identities in {args.dir} (issue one with 'hsa-host pki issue')")
    for i in rows:
        print(f"{i.name:<20} {i.role:<8} until {i.not_after:%Y-%m-%d}  key {'yes' if i.key else 'no '}  "
              f"{', '.join(i.sans)}  sha256 {i.fingerprint[:16]}")
    return 0
