"""Credentials of a multi-host run: which Zenoh file each role logs in with, and the refusal of
placeholder passwords.

``tfd auth init DIR`` (:mod:`services.auth_command`) writes the folder ``network.auth_dir``
names: a CA and the router's certificate, one random password per role, the router's password
file and access control, and one Zenoh file per role (``DIR/<role>.json5``).
"""

from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import os
import secrets
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

if TYPE_CHECKING:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

from common.config import ConfigError
from common.wire import Keys

ROLES = ("router", "replay", "learner", "actor", "viewer", "observer")
# passwords that mark a file as a template: refused, so that no shipped file logs anyone in
PLACEHOLDERS = frozenset(
    {"", "change-me", "CHANGE-ME", "changeme", "password", "SET-BY-TFD-AUTH-INIT"}
)


def role_file(auth_dir: str | Path, role: str) -> Path:
    """The Zenoh file role ``role`` logs in with, from a ``tfd auth init`` folder.

    Raises:
        ConfigError: the role is unknown or its file is missing.
    """
    key = "network.auth_dir"
    if role not in ROLES:
        raise ConfigError(f"{key}: no role {role!r}; the roles are {', '.join(ROLES)}", key)
    path = Path(auth_dir) / f"{role}.json5"
    if not path.is_file():
        raise ConfigError(f"{key}: {path} is missing (write the folder with tfd auth init)", key)
    return path


def _get(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def check_credentials(conf: zenoh.Config, source: str) -> None:
    """Refuse a Zenoh file whose user/password is a placeholder (a shipped template).

    Raises:
        ConfigError: naming ``source`` and the setting to fix.
    """
    usrpwd = _get(conf, "transport/auth/usrpwd")
    if not isinstance(usrpwd, dict) or usrpwd.get("user") is None:
        return  # no password login configured
    password = usrpwd.get("password")
    if not isinstance(password, str) or password in PLACEHOLDERS:
        key = "network.zenoh_config"
        raise ConfigError(
            f"{key}: {source} has the placeholder password {password!r} for user "
            f"{usrpwd.get('user')!r}; write real credentials with `tfd auth init DIR` and set "
            "network.auth_dir = DIR",
            key,
        )


def authenticates(conf: zenoh.Config) -> bool:
    """Whether a listening session checks who connects (a user/password dictionary)."""
    return _get(conf, "transport/auth/usrpwd/dictionary_file") is not None


# ----------------------------------------------------------------- tfd auth init
PLACEHOLDER = "SET-BY-TFD-AUTH-INIT"  # the password of the shipped templates (deploy/zenoh/)
CLIENT_ROLES = tuple(r for r in ROLES if r != "router")  # Zenoh clients of the router
SERVICES = ("replay", "learner", "actor", "viewer")  # roles that declare status and alive/
LISTEN_HOST = "0.0.0.0"  # the router's file listens on every IPv4 interface (TLS + passwords)
CERT_DAYS = 3650
SECRET_MODE, PUBLIC_MODE, DIR_MODE = 0o600, 0o644, 0o700

# What a grant lets a role do on a key, as the Zenoh messages the router takes from the role's
# sessions (ingress) and hands to them (egress). Receivers need egress rights too: the router
# checks a message once coming in from its sender and again going out to each receiver.
VERBS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # put samples; learn who subscribes (publisher matching)
    "publish": (("put",), ("declare_subscriber",)),
    # subscribe; be handed the samples
    "subscribe": (("declare_subscriber",), ("put",)),
    # send queries; be handed the replies
    "query": (("query",), ("reply",)),
    # declare a queryable and reply from it; be handed the queries
    "serve": (("declare_queryable", "reply"), ("query",)),
    # be handed queries only (status/** reaches every status queryable)
    "asked": ((), ("query",)),
    # declare a liveliness token
    "announce": (("liveliness_token",), ()),
    # liveliness queries and subscribers; be handed the tokens
    "watch": (("liveliness_query", "declare_liveliness_subscriber"), ("liveliness_token",)),
}
FLOWS = ("ingress", "egress")

K = Keys.ANY_RUN  # every key below in every run: tfd/*/...

# Per role: (verb, key expression), every key from common.wire.Keys. Default deny: nothing else
# passes.
GRANTS: dict[str, tuple[tuple[str, str], ...]] = {
    "router": (),  # its own session declares nothing; a client logging in as router gets nothing
    "replay": (
        ("serve", K.insert),
        ("serve", K.sample),
        ("subscribe", K.priorities),
        ("publish", K.stats),
    ),
    "learner": (
        ("publish", K.weights),
        ("publish", K.weights_bf16),
        ("serve", K.weights_latest),
        ("query", K.sample),
        ("publish", K.priorities),
        ("subscribe", K.telemetry_episodes),
        ("serve", K.config),
    ),
    "actor": (
        ("query", K.config),  # tfd join
        ("announce", K.claim("actor")),  # tfd actor --id auto
        ("watch", K.every_claim),
        ("query", K.insert),
        ("query", K.weights_latest),
        ("subscribe", K.weights),
        ("subscribe", K.weights_bf16),
        ("subscribe", K.stats),
        ("publish", K.telemetry_poses),
        ("publish", K.telemetry_frames),
        ("publish", K.telemetry_episodes),
    ),
    "viewer": (
        ("subscribe", K.telemetry_poses),
        ("subscribe", K.telemetry_frames),
        ("subscribe", K.telemetry_episodes),
        ("subscribe", K.stats),
    ),
    "observer": (  # tfd status and other tools: read-only
        ("query", K.config),
        ("watch", K.every_claim),
        ("subscribe", K.telemetry_poses),
        ("subscribe", K.telemetry_frames),
        ("subscribe", K.telemetry_episodes),
        ("subscribe", K.stats),
    ),
}


def grants(role: str) -> list[tuple[str, str]]:
    """Everything ``role`` may do: its :data:`GRANTS`, its own status queryable and liveliness
    token (a service), and for everyone (but the router) status queries and liveliness
    watching."""
    out = list(GRANTS[role])
    if role in SERVICES:
        out += [("serve", K.status(role, "*")), ("asked", K.every_status)]
        out += [("announce", K.alive(role, "*"))]
    if role != "router":
        out += [("query", K.every_status), ("watch", K.every_alive)]
    return out


def access_control() -> dict[str, Any]:
    """The router's ``access_control`` block: default deny, one subject per role (its
    username), and per role one rule for each verb and flow of its :func:`grants`."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in ROLES:
        keys_by_verb: dict[str, list[str]] = {}
        for verb, key in grants(role):
            keys_by_verb.setdefault(verb, []).append(key)
        ids = []
        for verb, keys in keys_by_verb.items():
            for flow, messages in zip(FLOWS, VERBS[verb], strict=True):
                if not messages:
                    continue
                rule_id = f"{role}-{verb}-{flow}"
                rules.append(
                    {
                        "id": rule_id,
                        "permission": "allow",
                        "flows": [flow],
                        "messages": list(messages),
                        "key_exprs": keys,
                    }
                )
                ids.append(rule_id)
        if ids:
            subjects.append({"id": role, "usernames": [role]})
            policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _host(value: str) -> str | ipaddress.IPv4Address | ipaddress.IPv6Address:
    """A ``--host``: an IP address (``[v6]`` brackets allowed) or a DNS name."""
    name = value.strip().strip("[]")
    try:
        return ipaddress.ip_address(name)
    except ValueError:
        pass
    if not name or any(c in name for c in " /:@*,") or name.startswith(".") or len(name) > 253:
        raise ValueError(f"--host {value!r} is neither an IP address nor a DNS name")
    return name.lower()


def endpoint(host: str | ipaddress.IPv4Address | ipaddress.IPv6Address, port: int) -> str:
    """The TLS endpoint of ``host``: ``tls/NAME:PORT``, ``tls/[V6]:PORT``."""
    text = f"[{host}]" if isinstance(host, ipaddress.IPv6Address) else str(host)
    return f"tls/{text}:{port}"


def _write(path: Path, data: str | bytes, mode: int) -> None:
    """Write ``path`` with permissions ``mode`` from its first byte (then renamed into place)."""
    raw = data.encode() if isinstance(data, str) else data
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)  # whatever the umask
        os.write(fd, raw)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _json5(comment: str, body: dict[str, Any]) -> str:
    """``body`` as JSON (which JSON5 reads), lists of strings on one line, after ``comment``."""

    def dump(value: Any, indent: str) -> str:
        inner = indent + "  "
        if isinstance(value, dict) and value:
            items = [f"{inner}{json.dumps(k)}: {dump(v, inner)}" for k, v in value.items()]
            return "{\n" + ",\n".join(items) + f"\n{indent}}}"
        if isinstance(value, list) and value and not all(isinstance(v, str) for v in value):
            return "[\n" + ",\n".join(inner + dump(v, inner) for v in value) + f"\n{indent}]"
        return json.dumps(value)

    lines = "".join(f"// {line}\n" for line in comment.splitlines())
    return lines + dump(body, "") + "\n"


def _certificates(
    hosts: list[str | ipaddress.IPv4Address | ipaddress.IPv6Address],
) -> dict[str, bytes]:
    """A CA, and the router's key and certificate signed by it for ``hosts`` (subjectAltName),
    ``localhost`` and 127.0.0.1; PEM, the keys unencrypted PKCS#8 (Zenoh reads them so)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    now = datetime.datetime.now(datetime.UTC)
    valid = (now - datetime.timedelta(hours=1), now + datetime.timedelta(days=CERT_DAYS))
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _ca_certificate(ca_key, valid)
    router_key = ec.generate_private_key(ec.SECP256R1())
    router = _router_certificate(router_key, ca_key, ca.subject, hosts, valid)

    def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    return {
        "ca.key": key_pem(ca_key),
        "ca.crt": ca.public_bytes(serialization.Encoding.PEM),
        "router.key": key_pem(router_key),
        "router.crt": router.public_bytes(serialization.Encoding.PEM),
    }


def _name(common: str) -> x509.Name:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "tfdueling"),
            x509.NameAttribute(NameOID.COMMON_NAME, common),
        ]
    )


def _usage(*allowed: str) -> x509.KeyUsage:
    from cryptography import x509

    flags = ("digital_signature", "content_commitment", "key_encipherment",
             "data_encipherment", "key_agreement", "key_cert_sign", "crl_sign",
             "encipher_only", "decipher_only")  # fmt: skip
    return x509.KeyUsage(**{flag: flag in allowed for flag in flags})


def _ca_certificate(
    key: ec.EllipticCurvePrivateKey, valid: tuple[datetime.datetime, datetime.datetime]
) -> x509.Certificate:
    """The run's CA, self-signed, for certificates only (path length 0)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    name = _name("tfdueling run CA")
    return (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage("digital_signature", "key_cert_sign", "crl_sign"), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
        .sign(key, hashes.SHA256())
    )


def _router_certificate(
    key: ec.EllipticCurvePrivateKey,
    ca_key: ec.EllipticCurvePrivateKey,
    ca_name: x509.Name,
    hosts: list[str | ipaddress.IPv4Address | ipaddress.IPv6Address],
    valid: tuple[datetime.datetime, datetime.datetime],
) -> x509.Certificate:
    """The router's server certificate, signed by the CA, naming ``hosts``, localhost and
    127.0.0.1."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    names: list[x509.GeneralName] = []
    for host in [*hosts, "localhost", ipaddress.ip_address("127.0.0.1")]:
        entry: x509.GeneralName = (
            x509.DNSName(host) if isinstance(host, str) else x509.IPAddress(host)
        )
        if entry not in names:
            names.append(entry)
    return (
        x509.CertificateBuilder()
        .subject_name(_name(str(hosts[0])))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_usage("digital_signature"), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
        )
        .sign(ca_key, hashes.SHA256())
    )


def init(
    directory: str | Path,
    hosts: list[str],
    port: int = 7447,
    force: bool = False,
    mounted_at: str | Path | None = None,
) -> list[Path]:
    """Write the folder ``network.auth_dir`` names (``tfd auth init``): a CA (``ca.key``,
    ``ca.crt``), the router's key and certificate for ``hosts`` (``router.key``,
    ``router.crt``), one random password per role in the router's dictionary (``users.txt``),
    the router's Zenoh file (``router.json5``: TLS on ``tls/0.0.0.0:PORT``, the dictionary, the
    :func:`access_control`) and one client file per other role (``<role>.json5``: connect to
    ``tls/<first host>:PORT``, the CA, the role's user and password). Keys and every file with a
    password are mode 0600, the folder 0700. ``mounted_at``: where the router reads the folder
    (a mounted Secret), if not where it is written. Returns the files written.

    Raises:
        ValueError: no host, or one that is neither an IP address nor a DNS name.
        FileExistsError: one of the files exists already and ``force`` is false.
    """
    if not hosts:
        raise ValueError("give at least one --host: the name or address actors reach the router at")
    if not 0 < port < 65536:
        raise ValueError(f"--port {port} is not a TCP port")
    parsed: list[str | ipaddress.IPv4Address | ipaddress.IPv6Address] = []
    for host in map(_host, hosts):
        if host not in parsed:
            parsed.append(host)
    folder = Path(directory).expanduser().resolve()
    _refuse_overwrite(folder, force)
    folder.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
    folder.chmod(DIR_MODE)
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    pems = _certificates(parsed)
    files: dict[str, tuple[str | bytes, int]] = {
        name: (pem, SECRET_MODE if name.endswith(".key") else PUBLIC_MODE)
        for name, pem in pems.items()
    }
    files["users.txt"] = ("".join(f"{r}:{passwords[r]}\n" for r in ROLES), SECRET_MODE)
    read_at = Path(mounted_at) if mounted_at else folder
    files["router.json5"] = (_router_file(read_at, port, passwords["router"]), SECRET_MODE)
    connect = endpoint(parsed[0], port)
    for role in CLIENT_ROLES:
        files[f"{role}.json5"] = (
            _client_file(role, connect, passwords[role], pems["ca.crt"]),
            SECRET_MODE,
        )
    written = []
    for file_name, (data, mode) in files.items():
        _write(folder / file_name, data, mode)
        written.append(folder / file_name)
    return written


def _refuse_overwrite(folder: Path, force: bool) -> None:
    names = ["ca.key", "ca.crt", "router.key", "router.crt", "users.txt"]
    names += [f"{role}.json5" for role in ROLES]
    existing = [folder / n for n in names if (folder / n).exists()]
    if existing and not force:
        raise FileExistsError(
            f"{folder} already holds {', '.join(p.name for p in existing)}: not overwritten "
            "(--force replaces every credential; each host then needs the new files)"
        )


def _router_file(read_at: Path, port: int, password: str) -> str:
    """``router.json5``: TLS with the folder's certificate (read at ``read_at``), the password
    dictionary and the access control."""
    router = {
        "mode": "router",
        "listen": {"endpoints": [endpoint(ipaddress.ip_address(LISTEN_HOST), port)]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "listen_private_key": str(read_at / "router.key"),
                    "listen_certificate": str(read_at / "router.crt"),
                    "root_ca_certificate": str(read_at / "ca.crt"),
                }
            },
            "auth": {
                "usrpwd": {
                    "user": "router",
                    "password": password,
                    "dictionary_file": str(read_at / "users.txt"),
                }
            },
        },
        "access_control": access_control(),
    }
    return _json5(
        "Written by `tfd auth init`: the Zenoh file of `tfd router` (network.auth_dir).\n"
        "TLS with this folder's certificate, a password per role (users.txt), and access\n"
        "control by role, default deny. Regenerate rather than edit.",
        router,
    )


def _client_file(role: str, connect: str, password: str, ca_pem: bytes) -> str:
    """``<role>.json5``: log in to the router at ``connect``, trusting only the run's CA,
    inline, so the file copied anywhere on another host still works on its own."""
    client = {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate_base64": base64.b64encode(ca_pem).decode()}},
            "auth": {"usrpwd": {"user": role, "password": password}},
        },
    }
    return _json5(
        f"Written by `tfd auth init`: the Zenoh file of role {role!r} (network.auth_dir).\n"
        f"It logs in to the router at {connect} over TLS, trusting only this folder's\n"
        "CA (ca.crt, inline here): the file works alone, wherever it is copied.",
        client,
    )
