"""A swarm's credentials (transport.credentials): make them, mint one for a member started by
hand, hand a host the ones it needs, or look at them.

  python -m deploy.credentials --swarm lab make [--san 10.0.0.1 ...]   CA and every role (run_swarm does it on first use)
  python -m deploy.credentials --swarm lab issue agent-100 [agent-101 ...]
  python -m deploy.credentials --swarm lab issue router --san 10.0.0.2  another name for the routers' certificate
  python -m deploy.credentials --swarm lab export --to DIR router agent-100   ca.crt (no CA key) and those pairs
  python -m deploy.credentials --swarm lab show

`--dir` defaults to ~/.sirl/<swarm>, the directory run_swarm.py uses. Keys are written 0600.
"""

from __future__ import annotations

import argparse
import sys

from cryptography.x509.oid import NameOID

from transport import cli, credentials, wire


def san(text: str) -> str:
    """An argparse type: a name for the routers' certificate (transport.credentials.san_name)."""
    try:
        return credentials.san_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m deploy.credentials", description=__doc__.split("\n\n")[0])
    ap.add_argument("--swarm", default="swarm", help="swarm name (default: swarm)")
    ap.add_argument("--dir", help="credentials directory (default: ~/.sirl/<swarm>)")
    sub = ap.add_subparsers(dest="op", required=True)
    make = sub.add_parser("make", help="the CA (if missing) and every role's certificate that is missing")
    make.add_argument(
        "--san", action="append", default=[], type=san, help="an address or name the routers are dialled at"
    )
    issue = sub.add_parser("issue", help="a new certificate and key for each subject (router, a role, agent-<id>)")
    issue.add_argument("subjects", nargs="+")
    issue.add_argument(
        "--san", action="append", default=[], type=san, help="router: one more address or name it is dialled at"
    )
    export = sub.add_parser("export", help="copy ca.crt and the subjects' pairs to another directory")
    export.add_argument("--to", required=True)
    export.add_argument("subjects", nargs="+")
    sub.add_parser("show", help="every certificate: subject, names, expiry")
    return ap


def show(creds: credentials.Credentials) -> None:
    """Every certificate with its state; a directory with none is refused (a mistyped --dir or
    --swarm would otherwise look like an empty swarm)."""
    certificates = sorted(creds.dir.glob("*.crt"))
    if not certificates:
        raise credentials.CredentialError(f"credentials: {creds.dir}: no certificates there (*.crt)")
    for path in certificates:
        subject = path.stem
        cert = creds.certificate(subject)
        cn = ",".join(str(a.value) for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME))
        try:
            state = "ok" if subject == credentials.CA else ("ok" if creds.identity(subject) else "")
        except credentials.CredentialError as exc:
            state = str(exc)
        names = " ".join(sorted(creds.names(subject))) if subject != credentials.CA else ""
        print(f"{subject:18} CN={cn:22} until {cert.not_valid_after_utc:%Y-%m-%d}  {state}  {names}".rstrip())


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        wire.check_swarm(args.swarm)
    except ValueError as exc:
        cli.fail(f"--swarm: {exc}")
    creds = credentials.Credentials(args.dir or credentials.default_dir(args.swarm))
    try:
        if args.op == "make":
            creds.make(args.swarm, args.san)
            print(f"credentials of swarm {args.swarm!r} in {creds.dir}")
        elif args.op == "issue":
            for subject in args.subjects:
                credentials.valid_subject(subject)
            for subject in args.subjects:
                me = creds.router(args.san, again=True) if subject == credentials.ROUTER else creds.issue(subject)
                print(f"issued {subject}: {me.cert} {me.key}")
        elif args.op == "export":
            print(f"wrote {creds.export(args.subjects, args.to)}")
        else:
            show(creds)
    except credentials.CredentialError as exc:
        cli.fail(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
