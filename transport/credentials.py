"""A swarm's credentials: one certificate authority (CA) per swarm and a certificate with its
private key per subject, for zenoh's mutual TLS (transport.bus) and the access-control policy
that names subjects by their certificate's common name (transport.acl).

Subjects: `router` (every router of the swarm: the embedded one of run_swarm and each
`deploy.router`; its certificate names the addresses clients reach it at), one per service
(`world`, `pheromone_server`, `virtual_agent`), `operator` (the launcher and the control
commands: swarmctl, the dashboard), `observer` (read-only taps: deploy.load, a dashboard
without operator rights) and one per agent, `agent-<id>`, minted when the agent is started.
Keys are ECDSA P-256. A directory holds `ca.crt`, `ca.key` and `<subject>.crt`,
`<subject>.key`; the directory is 0700 and every key file 0600. A host that only runs members
needs `ca.crt` and its members' pairs, not `ca.key` (`export`).
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import os
import re
import socket
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from transport import wire

CA = "ca"
ROUTER, OPERATOR, OBSERVER = "router", "operator", "observer"
SERVICES = ("world", "pheromone_server", "virtual_agent")
ROLES = (ROUTER, *SERVICES, OPERATOR, OBSERVER)  # made with the directory; agents on demand
AGENT = re.compile(r"agent-(0|[1-9][0-9]*)")
CA_NAME = ("sirl ", " CA")  # a swarm's CA is called "sirl <swarm> CA" (Credentials.swarm reads it back)
LOOPBACK = ("127.0.0.1", "::1", "localhost")
CA_DAYS, LEAF_DAYS = 3650, 825
OPERATOR_TAPS = ("tap-launcher", "tap-ctl", "tap-dashboard")  # taps that act on the swarm (ctl)


class CredentialError(RuntimeError):
    """A credential file is missing, unreadable, corrupt, expired or not of this swarm's CA."""


def default_dir(swarm: str) -> Path:
    """Where a swarm's credentials live unless --credentials says otherwise."""
    return Path.home() / ".sirl" / swarm


def valid_subject(subject: str) -> str:
    if subject not in ROLES and not (
        AGENT.fullmatch(subject) and wire.agent_id(subject.removeprefix("agent-")) is not None
    ):
        raise CredentialError(
            f"unknown subject {subject!r}: one of {', '.join(ROLES)} or agent-<id>, the id at most {wire.MAX_ID}"
        )
    return subject


def subjects_of(process: str) -> tuple[str, ...]:
    """The subjects a process of this node name may use, preferred first: an agent its own, a
    service its name, the launcher, swarmctl and the dashboard operator (else observer), any
    other tap observer."""
    if AGENT.fullmatch(process) or process in SERVICES or process == ROUTER:
        return (process,)
    if process in OPERATOR_TAPS:
        return (OPERATOR, OBSERVER)
    return (OBSERVER,)


@dataclass(frozen=True)
class Identity:
    """The files one process presents: the swarm's CA certificate, its own certificate and key."""

    subject: str
    ca: Path
    cert: Path
    key: Path


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write `data` to `path` atomically, created with `mode` (never a moment world-readable);
    a filesystem that refuses is a CredentialError naming the file, with no stray temporary."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)
        os.chmod(tmp, mode)
        tmp.replace(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise CredentialError(f"credentials: {path}: cannot write ({exc.strerror})") from None


def _private_dir(path: Path) -> None:
    """Make `path` (and its parents) a directory only its owner can enter; one that cannot be
    (a file is there, no permission) is a CredentialError naming it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        os.chmod(path, 0o700)
    except FileExistsError:
        raise CredentialError(f"credentials: {path}: not a directory") from None
    except OSError as exc:
        raise CredentialError(f"credentials: {path}: cannot make the directory ({exc.strerror})") from None


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


HOST_NAME = re.compile(
    r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*"
)


def san_name(name: str) -> str:
    """`name` if a client can dial a router at it (an IP address or a host name), else ValueError:
    a certificate naming anything else (`not_a*name`) would match no address it is dialled at."""
    with contextlib.suppress(ValueError):
        return str(ipaddress.ip_address(name))
    if not HOST_NAME.fullmatch(name):
        raise ValueError(f"{name!r} is neither an IP address nor a host name")
    return name


def _san(names: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for n in dict.fromkeys(names):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            try:
                out.append(x509.DNSName(san_name(n)))
            except ValueError as exc:
                raise CredentialError(f"credentials: the router's names: {exc}") from None
    return out


def local_addresses() -> list[str]:
    """The IPv4 addresses of this host's interfaces (Linux), for a router listening on all of them."""
    import fcntl
    import struct

    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            try:
                req = struct.pack("256s", name.encode()[:15])
                out.append(socket.inet_ntoa(fcntl.ioctl(s.fileno(), 0x8915, req)[20:24]))  # SIOCGIFADDR
            except OSError:  # no IPv4 address on it
                continue
    return out


def router_names(endpoints: Iterable[str]) -> list[str]:
    """The names a router listening on `endpoints` is dialled at: each host, or every address
    of this host for a wildcard (0.0.0.0, [::])."""
    out: list[str] = []
    for e in endpoints:
        host = host_of(e)
        out += [host] if host is not None else local_addresses()
    return out


def host_of(endpoint: str) -> str | None:
    """The host of a zenoh endpoint `proto/host:port` ([v6]:port too), None for a wildcard."""
    addr = endpoint.split("/", 1)[-1].split("#", 1)[0]
    host = addr[1 : addr.rindex("]")] if addr.startswith("[") else addr.rsplit(":", 1)[0]
    return None if host in ("0.0.0.0", "::", "") else host


def on_loopback(endpoint: str) -> bool:
    """Whether a zenoh endpoint is reachable only from this host."""
    host = host_of(endpoint)
    if host == "localhost":
        return True
    try:
        return host is not None and ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Credentials:
    """The credentials directory of one swarm."""

    def __init__(self, directory: str | os.PathLike[str]):
        self.dir = Path(directory).expanduser()

    def path(self, subject: str, kind: str) -> Path:
        return self.dir / f"{subject}.{kind}"

    # ------------------------------------------------------------ reading

    def _has(self, subject: str, kind: str) -> bool:
        """Whether `subject`'s file of `kind` is there (one that cannot be looked at: a CredentialError)."""
        path = self.path(subject, kind)
        try:
            return path.exists()
        except OSError as exc:
            raise CredentialError(f"credentials: {path}: cannot read ({exc.strerror})") from None

    def _read(self, path: Path) -> bytes:
        try:
            return path.read_bytes()
        except FileNotFoundError:
            raise CredentialError(f"credentials: {path}: missing") from None
        except OSError as exc:
            raise CredentialError(f"credentials: {path}: cannot read ({exc.strerror})") from None

    def certificate(self, subject: str) -> x509.Certificate:
        path = self.path(subject, "crt")
        try:
            return x509.load_pem_x509_certificate(self._read(path))
        except ValueError:
            raise CredentialError(f"credentials: {path}: not a PEM certificate (corrupt?)") from None

    def private_key(self, subject: str) -> ec.EllipticCurvePrivateKey:
        path = self.path(subject, "key")
        try:
            key = serialization.load_pem_private_key(self._read(path), password=None)
        except (ValueError, TypeError):
            raise CredentialError(f"credentials: {path}: not an unencrypted PEM private key (corrupt?)") from None
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise CredentialError(f"credentials: {path}: not an ECDSA key")
        return key

    def identity(self, subject: str) -> Identity:
        """`subject`'s files, checked: both there and readable, the key that of the certificate,
        the certificate this CA's, for this subject and in date."""
        valid_subject(subject)
        ca, cert, key = self.certificate(CA), self.certificate(subject), self.private_key(subject)
        where = self.path(subject, "crt")
        if cert.public_key() != key.public_key():
            raise CredentialError(f"credentials: {where}: does not match {self.path(subject, 'key')}")
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            raise CredentialError(f"credentials: {where}: not issued by {self.path(CA, 'crt')}") from None
        cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
        if cns != [subject]:
            raise CredentialError(f"credentials: {where}: made for {cns}, not {subject!r}")
        now = datetime.datetime.now(datetime.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise CredentialError(f"credentials: {where}: expired on {cert.not_valid_after_utc:%Y-%m-%d}")
        return Identity(subject, self.path(CA, "crt"), where, self.path(subject, "key"))

    def identity_of(self, process: str) -> Identity:
        """The identity a process of this node name presents (subjects_of, the first one here)."""
        options = subjects_of(process)
        for subject in options[:-1]:
            if self._has(subject, "crt"):
                return self.identity(subject)
        return self.identity(options[-1])

    def swarm(self) -> str | None:
        """The swarm this directory's CA was made for (its name, `sirl <swarm> CA`), None if it
        names none."""
        cns = self.certificate(CA).subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        name = str(cns[0].value) if cns else ""
        swarm = name.removeprefix(CA_NAME[0]).removesuffix(CA_NAME[1])
        return swarm if swarm and name == f"{CA_NAME[0]}{swarm}{CA_NAME[1]}" else None

    # ------------------------------------------------------------ minting

    def has_ca(self) -> bool:
        return self._has(CA, "key")

    def make(self, swarm: str, router_names: Iterable[str] = ()) -> Credentials:
        """The CA (on first use) and every role's certificate that is missing; the router's
        again if it lacks one of `router_names` (addresses its clients and peers dial)."""
        if not self.has_ca():
            if self._has(CA, "crt"):
                raise CredentialError(f"credentials: {self.path(CA, 'key')}: missing (cannot mint certificates)")
            self._make_ca(swarm)
        for role in ROLES:
            if role == ROUTER:
                self.router(router_names)
            elif not self._has(role, "crt"):
                self.issue(role)
            else:
                self.identity(role)  # a corrupt or foreign one is said now, not by a child later
        return self

    def _make_ca(self, swarm: str) -> None:
        _private_dir(self.dir)
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _ca_certificate(key, f"{CA_NAME[0]}{swarm}{CA_NAME[1]}")
        _write(self.path(CA, "key"), _pem_key(key), 0o600)
        _write(self.path(CA, "crt"), cert.public_bytes(serialization.Encoding.PEM), 0o644)

    def issue(self, subject: str, names: Iterable[str] = ()) -> Identity:
        """A new key and certificate for `subject` (CN = subject), signed by this CA; for the
        router, `names` (addresses and host names) go into its subjectAltName with loopback's."""
        valid_subject(subject)
        ca_key, ca = self.private_key(CA), self.certificate(CA)
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.UTC)
        builder = (
            x509.CertificateBuilder()
            .subject_name(_name(subject))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=LEAF_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(True, False, False, False, False, False, False, False, False), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        )
        if subject == ROUTER:  # the names clients check when they dial a router
            builder = builder.add_extension(x509.SubjectAlternativeName(_san([*LOOPBACK, *names])), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        _write(self.path(subject, "key"), _pem_key(key), 0o600)
        _write(self.path(subject, "crt"), cert.public_bytes(serialization.Encoding.PEM), 0o644)
        return self.identity(subject)

    def names(self, subject: str) -> set[str]:
        """The subjectAltNames of `subject`'s certificate, as strings."""
        try:
            san = self.certificate(subject).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        except x509.ExtensionNotFound:
            return set()
        return {str(n.value) for n in san}

    def router(self, names: Iterable[str] = (), again: bool = False) -> Identity:
        """The routers' certificate, issued again (keeping the names it had) when it is missing
        or lacks one of `names` or the host's own name, or when asked `again`."""
        wanted = {n for n in names if n} | {socket.gethostname()}
        if self._has(ROUTER, "crt"):
            have = self.names(ROUTER)
            if wanted <= have and not again:
                return self.identity(ROUTER)
            wanted |= have
        return self.issue(ROUTER, sorted(wanted))

    def agent(self, agent: int) -> Identity:
        """Agent `agent`'s identity, minted if it has none yet (the launcher, as it starts it)."""
        subject = f"agent-{agent}"
        if self._has(subject, "crt") and self._has(subject, "key"):
            return self.identity(subject)
        return self.issue(subject)

    def export(self, subjects: Iterable[str], to: str | os.PathLike[str]) -> Path:
        """Copy the CA certificate (not its key) and `subjects`' pairs into `to`, for a host that
        only runs those members: all read and checked before the first is written, so a
        missing or bad one leaves nothing behind."""
        out = Path(to).expanduser()
        if out.resolve() == self.dir.resolve():
            raise CredentialError(f"credentials: export to {out}: that is the credentials directory itself")
        files = {"ca.crt": (self._read(self.path(CA, "crt")), 0o644)}
        for subject in subjects:
            me = self.identity(subject)
            files[me.key.name] = (self._read(me.key), 0o600)
            files[me.cert.name] = (self._read(me.cert), 0o644)
        _private_dir(out)
        for name, (data, mode) in files.items():
            _write(out / name, data, mode)
        return out


def _ca_certificate(key: ec.EllipticCurvePrivateKey, cn: str) -> x509.Certificate:
    """A self-signed CA certificate for `key`, valid for CA_DAYS (from 5 minutes ago)."""
    now, name = datetime.datetime.now(datetime.UTC), _name(cn)
    return (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )  # key_cert_sign, crl_sign
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )


def warm() -> None:
    """Build OpenSSL's lazily made state (its providers, the P-256 curve, the PEM and X.509
    readers) now, with a throwaway key and certificate read back and checked as `identity`
    checks a process's own: the launcher's forkserver calls it, so that every process forked
    from it shares that state instead of building its own (docs/scaling.md)."""
    key = ec.generate_private_key(ec.SECP256R1())
    cert = _ca_certificate(key, "warm-up")
    read = x509.load_pem_x509_certificate(cert.public_bytes(serialization.Encoding.PEM))
    read.verify_directly_issued_by(read)
    serialization.load_pem_private_key(_pem_key(key), password=None)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
