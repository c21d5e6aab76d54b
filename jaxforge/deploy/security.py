"""Security of the line's OPC-UA endpoint: certificates, trusted peers, users and roles (docs/deployment.md,
"Security").

* **Certificates** (:class:`Pki`): every application (the PLC, each controller, each operator client) has a
  folder ``own/`` (``cert.der``, ``key.pem``: an RSA-2048 self-signed application certificate whose
  SubjectAltName carries the application URI and the host), ``trusted/`` (the certificates of the peers it
  accepts, copied there by whoever commissions the line) and ``rejected/`` (the certificates of peers it
  refused, kept so that a person can look at them and move one to ``trusted/``).  The certificate is made on
  first start (or by ``python -m jaxforge.deploy certs``).  Trust is explicit: a peer's certificate must be
  in ``trusted/`` byte for byte (pinned, no chain of authorities), and within its validity dates.
* **Users** (:class:`PasswordFile`): a text file, one user a line, ``name role scrypt$N$r$p$salt$hash``
  (hashlib.scrypt, 16 bytes of salt per user); ``python -m jaxforge.deploy user add NAME --role ROLE``.
  Roles (:data:`ROLES`): ``operator`` reads, ``controller`` also writes the setpoints and its status (under
  the lease), ``engineer`` also writes the line's parameters (the recipe powers) and may release a lease.
* **Requests** (:class:`LineRuleset`): no role may change the address space (AddNodes, DeleteNodes, their
  references) or register servers; a secure endpoint answers nothing but discovery on a channel without
  security.  What a write may do, item by item, is the PLC's (:mod:`jaxforge.deploy.plc`).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import hmac
import ipaddress
import logging
import os
import secrets
import socket
from pathlib import Path

log = logging.getLogger("jaxforge.deploy.security")

#: What each role may write (besides reading everything): the kinds of writable node of the PLC.
ROLES = {"operator": frozenset(),
         "controller": frozenset({"setpoint", "status", "lease"}),
         "engineer": frozenset({"setpoint", "status", "lease", "parameter", "alarm"})}
SERVER_URI = "urn:jaxforge:twin-plc"
CONTROLLER_URI = "urn:jaxforge:edge-controller"
CLIENT_URI = "urn:jaxforge:client"
HMI_URI = "urn:jaxforge:hmi"  # the operator screen (python -m jaxforge.deploy hmi)
#: The aggregating server (python -m jaxforge.deploy aggregate): one certificate for its client side (its one
#: session on the PLC) and its server side (the readers' sessions), as an aggregating server has one
#: application instance certificate.
AGGREGATOR_URI = "urn:jaxforge:aggregator"
SCRYPT = dict(n=2 ** 14, r=8, p=1)  # about 40 ms a check: cheap for a login, slow for a guesser
POLICIES = ("Basic256Sha256", "Aes256Sha256RsaPss")  # SignAndEncrypt only


def _require(name: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {sorted(allowed)}, got {value!r}")


# ------------------------------------------------------------------------------------------ certificates
class Pki:
    """An application's certificate folder: ``own/cert.der``, ``own/key.pem``, ``trusted/``, ``rejected/``."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.cert, self.key = self.folder / "own" / "cert.der", self.folder / "own" / "key.pem"
        self.trusted, self.rejected = self.folder / "trusted", self.folder / "rejected"

    def ensure(self, name: str, uri: str, hosts=(), days: int = 365 * 5) -> bool:
        """Make the own certificate if there is none (True: made now).  ``hosts``: names and addresses the
        application is reached at (the machine's name and 127.0.0.1 are always in)."""
        for d in (self.cert.parent, self.trusted, self.rejected):
            d.mkdir(parents=True, exist_ok=True)
        if self.cert.is_file() and self.key.is_file():
            return False
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import rsa
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                             x509.NameAttribute(NameOID.ORGANIZATION_NAME, "jaxforge")])
        alt = [x509.UniformResourceIdentifier(uri)]
        for h in dict.fromkeys((socket.gethostname(), "localhost", "127.0.0.1", *hosts)):
            try:
                alt.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                alt.append(x509.DNSName(h))
        now = datetime.datetime.now(datetime.timezone.utc)
        cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=True, key_encipherment=True,
                                             data_encipherment=True, key_agreement=False, key_cert_sign=False,
                                             crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .sign(key, hashes.SHA256()))
        self.key.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
        os.chmod(self.key, 0o600)
        self.cert.write_bytes(cert.public_bytes(serialization.Encoding.DER))
        log.info("made the certificate %s (%s)", self.cert, uri)
        return True

    def trust(self, cert_file, name: str | None = None) -> Path:
        """Copy a peer's certificate (DER or PEM) into ``trusted/`` (as DER)."""
        der = _der(Path(cert_file).read_bytes())
        self.trusted.mkdir(parents=True, exist_ok=True)
        out = self.trusted / f"{name or Path(cert_file).stem}.der"
        out.write_bytes(der)
        return out

    def trusted_ders(self) -> set:
        """The trusted certificates, DER bytes (read anew each time: trusting a peer needs no restart)."""
        out = set()
        for p in sorted(self.trusted.glob("*")) if self.trusted.is_dir() else ():
            if p.suffix.lower() in (".der", ".pem", ".crt", ".cer"):
                try:
                    out.add(_der(p.read_bytes()))
                except ValueError as err:
                    log.warning("trusted certificate %s unreadable: %s", p, err)
        return out


def _der(data: bytes) -> bytes:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        cert = x509.load_pem_x509_certificate(data) if data.lstrip().startswith(b"-----") else \
            x509.load_der_x509_certificate(data)
    except ValueError as err:
        raise ValueError(f"not a certificate (DER or PEM): {err}") from None
    return cert.public_bytes(serialization.Encoding.DER)


def fingerprint(der: bytes) -> str:
    return hashlib.sha256(der).hexdigest()[:16]


class PinnedValidator:
    """asyncua's certificate validator: the peer's certificate must be in ``pki.trusted`` and within its dates;
    a refused one is stored in ``pki.rejected`` and reported to ``on_refused(text)``."""

    def __init__(self, pki: Pki, on_refused=None):
        self.pki, self.on_refused = pki, on_refused

    async def __call__(self, cert, app_description):
        from asyncua import ua
        from asyncua.common.utils import ServiceError
        from cryptography.hazmat.primitives import serialization

        der = cert.public_bytes(serialization.Encoding.DER)
        now = datetime.datetime.now(datetime.timezone.utc)
        who = getattr(getattr(app_description, "ApplicationUri", None), "__str__", lambda: "?")()
        if der not in self.pki.trusted_ders():
            self.pki.rejected.mkdir(parents=True, exist_ok=True)
            (self.pki.rejected / f"{fingerprint(der)}.der").write_bytes(der)
            self._refused(f"untrusted certificate {fingerprint(der)} of {who} (stored in {self.pki.rejected})")
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            self._refused(f"certificate {fingerprint(der)} of {who} outside its validity dates")
            raise ServiceError(ua.StatusCodes.BadCertificateTimeInvalid)

    def _refused(self, text: str):
        log.warning("refused: %s", text)
        if self.on_refused is not None:
            self.on_refused(text)


# ----------------------------------------------------------------------------------------------- users
def hash_password(password: str, salt: bytes | None = None) -> str:
    salt = secrets.token_bytes(16) if salt is None else salt
    digest = hashlib.scrypt(password.encode(), salt=salt, dklen=32, **SCRYPT)
    return f"scrypt${SCRYPT['n']}${SCRYPT['r']}${SCRYPT['p']}${salt.hex()}${digest.hex()}"


def check_password(password: str, stored: str) -> bool:
    try:
        kind, n, r, p, salt, digest = stored.split("$")
        if kind != "scrypt":
            return False
        got = hashlib.scrypt(password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p), dklen=32)
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got.hex(), digest)


class PasswordFile:
    """``name role scrypt$N$r$p$salt$hash`` a line; ``#`` comments.  Errors name the file and line."""

    def __init__(self, path):
        self.path = Path(path)
        self.users = {}  # name -> (role, stored hash)
        if self.path.is_file():
            for k, line in enumerate(self.path.read_text().splitlines(), 1):
                line = line.strip()
                if not line or line.startswith("#"):
                    continue
                parts = line.split()
                if len(parts) != 3 or parts[1] not in ROLES or not parts[2].startswith("scrypt$"):
                    raise ValueError(f"{self.path}, line {k}: expected 'name role scrypt$...' with role one of "
                                     f"{sorted(ROLES)}, got {line[:60]!r}")
                self.users[parts[0]] = (parts[1], parts[2])

    def add(self, name: str, role: str, password: str) -> None:
        _require("role", role, ROLES)
        if not name or any(c.isspace() for c in name):
            raise ValueError(f"user name must be non-empty without spaces, got {name!r}")
        if len(password) < 8:
            raise ValueError("password must have at least 8 characters")
        self.users[name] = (role, hash_password(password))
        self.save()

    def remove(self, name: str) -> None:
        if name not in self.users:
            raise ValueError(f"no user {name!r} in {self.path}")
        del self.users[name]
        self.save()

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_text("# jaxforge OPC-UA users: name role scrypt$N$r$p$salt$hash (python -m jaxforge.deploy user)\n"
                       + "".join(f"{n} {r} {h}\n" for n, (r, h) in sorted(self.users.items())))
        os.chmod(tmp, 0o600)
        os.replace(tmp, self.path)

    def role(self, name, password) -> str | None:
        """The user's role if the password is right, else None (the same work either way)."""
        role, stored = self.users.get(name, (None, hash_password("x" * 8, b"\0" * 16)))
        ok = check_password(password or "", stored)
        return role if ok and role is not None else None


def line_user(name: str, role: str):
    """A session's user: a new object per session (the lease is held by one session), asyncua's User role for
    its own access checks, ``line_role`` for the line's."""
    from asyncua.crypto.permission_rules import User, UserRole

    @dataclasses.dataclass(eq=False)
    class LineUser(User):
        line_role: str = "operator"

    return LineUser(role=UserRole.User, name=name, line_role=role)


class LineUserManager:
    """Users from a password file; anonymous only in an insecure demo (``anonymous_role``).  No Admin: asyncua's
    default user manager (any password for ``admin``) is replaced.  A refused login goes to ``on_refused``."""

    def __init__(self, users: PasswordFile | None, anonymous_role: str | None = None, on_refused=None):
        self.users, self.anonymous_role, self.on_refused = users, anonymous_role, on_refused

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if username:
            role = self.users.role(username, password) if self.users is not None else None
            if role is None:
                if self.on_refused:
                    self.on_refused(f"login refused for user {username!r}")
                return None
            return line_user(username, role)
        if self.anonymous_role is not None:
            return line_user("anonymous", self.anonymous_role)
        from asyncua import ua
        from asyncua.common.utils import ServiceError

        if self.on_refused:
            self.on_refused("anonymous login refused")
        raise ServiceError(ua.StatusCodes.BadIdentityTokenRejected)


def _request_ids():
    from asyncua import ua

    ids = lambda *names: frozenset(ua.NodeId(getattr(ua.ObjectIds, f"{n}Request_Encoding_DefaultBinary"))  # noqa
                                   for n in names)
    discovery = ids("GetEndpoints", "FindServers", "CloseSecureChannel", "CreateSession", "ActivateSession",
                    "CloseSession")
    session = ids("Read", "Write", "Browse", "BrowseNext", "TranslateBrowsePathsToNodeIds", "RegisterNodes",
                  "UnregisterNodes", "CreateSubscription", "ModifySubscription", "DeleteSubscriptions",
                  "TransferSubscriptions", "CreateMonitoredItems", "ModifyMonitoredItems", "DeleteMonitoredItems",
                  "SetMonitoringMode", "SetPublishingMode", "SetTriggering", "Publish", "Republish", "HistoryRead",
                  "Call")
    return discovery, session


class LineRuleset:
    """asyncua's permission ruleset: what a session may ask for.  Reading, browsing and subscribing for every
    role, writes for every role (each item is then checked by the PLC, which answers per item), nothing that
    changes the address space for anyone.  ``discovery_only``: a channel without security on a secure
    endpoint: nothing but discovery.  A refusal goes to ``on_refused``."""

    def __init__(self, discovery_only: bool = False, on_refused=None):
        self.discovery_only, self.on_refused = discovery_only, on_refused
        self._discovery, self._session = _request_ids()

    def check_validity(self, user, action_type_id, body) -> bool:
        if action_type_id in self._discovery:
            return True
        if not self.discovery_only and action_type_id in self._session and hasattr(user, "line_role"):
            return True
        if self.on_refused:
            from asyncua import ua

            what = getattr(action_type_id, "Identifier", action_type_id)
            what = ua.ObjectIdNames.get(what, str(what)).replace("Request_Encoding_DefaultBinary", "")
            self.on_refused(f"request {what} refused for {getattr(user, 'name', None)!r}"
                            + (" on a channel without security" if self.discovery_only else ""))
        return False


@dataclasses.dataclass
class ServerSecurity:
    """How the PLC's endpoint is secured.  ``insecure``: SecurityPolicy None, anonymous clients with the
    ``anonymous_role`` (a local demo only); otherwise ``pki`` and ``users`` are needed."""

    pki: Pki | None = None
    users: PasswordFile | None = None
    insecure: bool = False
    anonymous_role: str = "controller"
    hosts: tuple = ()

    def __post_init__(self):
        if not self.insecure and (self.pki is None or self.users is None):
            raise ValueError("a secure endpoint needs a certificate folder (--pki) and a password file (--users); "
                             "--insecure for a local demo")
        _require("anonymous_role", self.anonymous_role, ROLES)


@dataclasses.dataclass
class ClientSecurity:
    """How a client (the controller) connects: its certificate folder (its ``trusted/`` holds the PLC's
    certificate), user name and password, and the policy (SignAndEncrypt).  ``insecure``: None, anonymous."""

    pki: Pki | None = None
    user: str | None = None
    password: str | None = None
    policy: str = "Basic256Sha256"
    insecure: bool = False
    uri: str = CONTROLLER_URI

    def __post_init__(self):
        _require("policy", self.policy, POLICIES)
        if not self.insecure and (self.pki is None or not self.user):
            raise ValueError("a secure connection needs a certificate folder (--pki) and a user (--user, with "
                             "--password-file or JAXFORGE_OPCUA_PASSWORD); --insecure for a local demo")

    async def apply(self, client, on_refused=None) -> None:
        """Set up an asyncua ``Client`` before ``connect()``: the policy with the own certificate, the server's
        certificate checked against ``trusted/``, the user's credentials."""
        if self.insecure:
            return
        from asyncua import ua
        from asyncua.crypto import security_policies

        names = {CONTROLLER_URI: "jaxforge edge controller", HMI_URI: "jaxforge hmi",
                 AGGREGATOR_URI: "jaxforge aggregator"}
        self.pki.ensure(names.get(self.uri, "jaxforge client"), self.uri)
        client.application_uri = self.uri
        client.certificate_validator = PinnedValidator(self.pki, on_refused)
        await client.set_security(getattr(security_policies, f"SecurityPolicy{self.policy}"), str(self.pki.cert),
                                  str(self.pki.key), mode=ua.MessageSecurityMode.SignAndEncrypt)
        client.set_user(self.user)
        client.set_password(self.password or "")


async def secure_server(server, security: ServerSecurity, on_refused, name: str = "jaxforge twin PLC",
                        uri: str = SERVER_URI) -> None:
    """Set up an asyncua ``Server`` (after ``init()``, before ``start()``): its policies, certificate (made as
    ``name``, ``uri`` if there is none), trusted clients, users and request rules; no built-in Admin."""
    from asyncua import ua

    server.allow_remote_admin(False)
    if security.insecure:
        log.warning("INSECURE endpoint (SecurityPolicy None, anonymous clients are %s): a local demo only",
                    security.anonymous_role)
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity], permission_ruleset=LineRuleset(
            on_refused=on_refused))
        server.set_identity_tokens([ua.AnonymousIdentityToken, ua.UserNameIdentityToken])
        server.iserver.set_user_manager(LineUserManager(security.users, security.anonymous_role, on_refused))
        return
    security.pki.ensure(name, uri, security.hosts)
    await server.load_certificate(str(security.pki.cert))
    await server.load_private_key(str(security.pki.key))
    server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
                                ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt],
                               permission_ruleset=LineRuleset(on_refused=on_refused))
    server.set_identity_tokens([ua.UserNameIdentityToken])
    server.iserver.set_user_manager(LineUserManager(security.users, None, on_refused))
    server.set_certificate_validator(PinnedValidator(security.pki, on_refused))


def guard_none_channel(server, on_refused) -> None:
    """After ``start()``: asyncua opens a channel without security on any endpoint (its fallback) and then checks
    no request rules on it; a factory for that channel with discovery-only rules closes the gap.  Anonymous
    tokens, not offered by the endpoints, reach the user manager, which refuses them and counts the attempt."""
    from asyncua import ua
    from asyncua.crypto import security_policies

    server.iserver.supported_tokens = (ua.UserNameIdentityToken, ua.AnonymousIdentityToken)
    server._policies.append(security_policies.SecurityPolicyFactory(
        security_policies.SecurityPolicyNone, ua.MessageSecurityMode.None_,
        permission_ruleset=LineRuleset(discovery_only=True, on_refused=on_refused)))
