"""`clearance secure-init`: passwords, certificates and the access-controlled Zenoh configs, from the shipped templates.

The templates (``clearance/server/ops/configs/secure/*.json5``) hold the policy:
writers may put / delete clouds and stream scan lines, readers may only
query, anyone else gets nothing. This command fills them in for one
deployment and writes, into ``--out DIR`` (files private, mode 0600):

- ``users.txt``: the Zenoh usrpwd dictionary, one ``user:password`` a line
  (fresh random passwords);
- ``server.json5``: ``clearance serve --config`` — the server enforces the ACL;
- ``router.json5``: ``clearance router --config`` — the router enforces it
  (multi-host layout), and ``server-client.json5`` for the server behind it;
- ``<identity>.json5`` for every writer and reader (client mode).

With ``--tls`` the endpoints become ``tls/...`` with mutual TLS: a CA, a
certificate for the listening node and one per identity are made with the
``openssl`` command (``tls/`` under DIR), so traffic is encrypted and only
holders of a CA-signed certificate can even connect; the user/password then
still tells the identities apart.
"""
from __future__ import annotations

import argparse
import importlib.resources
import ipaddress
import json
import os
import re
import secrets
import subprocess
import sys
from pathlib import Path
from typing import Any

from clearance.proto.config import DEFAULT_ENDPOINT, command_main

TEMPLATES = ("server.json5", "router.json5", "client.json5")
SERVER_USER = "server"
ROUTER_USER = "router"
_USER_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def load_template(name: str) -> Any:
    """A shipped template as a dict: strict JSON once its ``//`` comment lines are removed."""
    ref = importlib.resources.files("clearance.server.ops").joinpath("configs", "secure", name)
    text = ref.read_text(encoding="utf-8")
    return json.loads("\n".join("" if ln.lstrip().startswith("//") else ln for ln in text.splitlines()))


def fill(node: Any, values: dict[str, Any]) -> Any:
    """``node`` with every "@@KEY@@" string replaced by values[KEY]; in a list, a list value is spliced in."""
    if isinstance(node, dict):
        return {k: fill(v, values) for k, v in node.items()}
    if isinstance(node, list):
        out: list[Any] = []
        for x in node:
            y = fill(x, values)
            if isinstance(x, str) and isinstance(y, list):
                out.extend(y)
            else:
                out.append(y)
        return out
    if isinstance(node, str) and node.startswith("@@") and node.endswith("@@"):
        key = node[2:-2]
        if key not in values:
            raise KeyError(f"template placeholder {node} has no value")
        return values[key]
    return node


def _private_write(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.chmod(path, 0o600)


def _write_config(path: Path, cfg: dict, what: str) -> None:
    _private_write(path, f"// {what}\n// Written by `clearance secure-init`; keep it private.\n"
                   + json.dumps(cfg, indent=2) + "\n")


def _tls_endpoint(ep: str) -> str:
    proto, _, rest = ep.partition("/")
    return "tls/" + rest if proto in ("tcp", "tls") else ep


def _host_of(ep: str) -> str:
    rest = ep.partition("/")[2]
    host = rest.rsplit(":", 1)[0]
    return host.strip("[]")


# ------------------------------------------------------------------- TLS
def _openssl(*args: str) -> None:
    r = subprocess.run(["openssl", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {' '.join(args[:2])} failed: {r.stderr.strip()}")


def make_certificates(tls_dir: Path, hosts: list[str], identities: list[str], *, days: int = 825) -> dict[str, Any]:
    """A CA, a certificate valid for ``hosts`` (names or IPs) for the listening node (server or router), and a client certificate per identity.

    Returns the paths: {"ca": ..., "listener": (cert, key), identity: (cert, key), ...}.
    """
    tls_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(tls_dir, 0o700)
    ca_key, ca_crt = tls_dir / "ca.key", tls_dir / "ca.pem"
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-days", str(days),
             "-subj", "/CN=clearance-ca", "-keyout", str(ca_key), "-out", str(ca_crt),
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    out: dict[str, Any] = {"ca": ca_crt}

    def leaf(name: str, san: list[str], usage: str) -> tuple[Path, Path]:
        key, csr, crt, ext = (tls_dir / f"{name}.{s}" for s in ("key", "csr", "pem", "ext"))
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-subj", f"/CN={name}",
                 "-keyout", str(key), "-out", str(csr))
        lines = ["basicConstraints=CA:FALSE", "keyUsage=critical,digitalSignature", f"extendedKeyUsage={usage}"]
        if san:
            lines.append("subjectAltName=" + ",".join(san))
        ext.write_text("\n".join(lines) + "\n")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_crt), "-CAkey", str(ca_key), "-CAcreateserial",
                 "-days", str(days), "-sha256", "-extfile", str(ext), "-out", str(crt))
        csr.unlink()
        ext.unlink()
        os.chmod(key, 0o600)
        return crt, key

    san = []
    for h in dict.fromkeys(["localhost", "127.0.0.1", *hosts]):
        try:
            ipaddress.ip_address(h)
            san.append(f"IP:{h}")
        except ValueError:
            san.append(f"DNS:{h}")
    out["listener"] = leaf("listener", san, "serverAuth,clientAuth")
    for ident in identities:
        out[ident] = leaf(ident, [f"DNS:{ident}"], "clientAuth")
    os.chmod(ca_key, 0o600)
    return out


def _tls_listen(certs: dict[str, Any]) -> dict[str, Any]:
    crt, key = certs["listener"]
    return {"link": {"tls": {"listen_certificate": str(crt), "listen_private_key": str(key),
                              "root_ca_certificate": str(certs["ca"]), "enable_mtls": True,
                              "connect_certificate": str(crt), "connect_private_key": str(key)}}}


def _tls_connect(certs: dict[str, Any], ident: str) -> dict[str, Any]:
    crt, key = certs[ident]
    return {"link": {"tls": {"root_ca_certificate": str(certs["ca"]), "enable_mtls": True,
                              "connect_certificate": str(crt), "connect_private_key": str(key)}}}


# ------------------------------------------------------------------ init
def secure_init(out_dir: str | os.PathLike, *, listen: str = DEFAULT_ENDPOINT, connect: str | None = None,
                readers: tuple[str, ...] = ("reader",), writers: tuple[str, ...] = ("writer",),
                tls: bool = False, tls_hosts: tuple[str, ...] = ()) -> dict[str, Any]:
    """Write the configs of one deployment into ``out_dir``; returns {"passwords": {user: pw}, "files": {...}}.

    listen : the endpoint the enforcing node (server or router) listens on.
    connect : the endpoint clients connect to (default: ``listen``; give the
        host's address when listening on 0.0.0.0).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    for u in (*readers, *writers):
        if not _USER_RE.match(u) or u in (SERVER_USER, ROUTER_USER):
            raise ValueError(f"identity: expected 1-64 of [A-Za-z0-9_.-], not {SERVER_USER!r} / {ROUTER_USER!r}, got {u!r}")
    if set(readers) & set(writers):
        raise ValueError(f"identities {sorted(set(readers) & set(writers))} are both readers and writers")
    connect = connect or listen
    if tls:
        listen, connect = _tls_endpoint(listen), _tls_endpoint(connect)
    users = [SERVER_USER, ROUTER_USER, *writers, *readers]
    pw = {u: secrets.token_urlsafe(24) for u in users}
    dictionary = out / "users.txt"
    _private_write(dictionary, "".join(f"{u}:{pw[u]}\n" for u in users))
    certs = make_certificates(out / "tls", [_host_of(listen), _host_of(connect), *tls_hosts],
                              [*writers, *readers, SERVER_USER]) if tls else None
    files: dict[str, Path] = {"users": dictionary}
    common = {"LISTEN": listen, "DICTIONARY_FILE": str(dictionary.resolve()), "READERS": list(readers),
              "WRITERS": list(writers), "SERVER_USER": SERVER_USER, "SERVER_PASSWORD": pw[SERVER_USER],
              "ROUTER_USER": ROUTER_USER, "ROUTER_PASSWORD": pw[ROUTER_USER]}
    for name, what in (("server", "clearance serve --config: the server enforces the ACL"),
                       ("router", "clearance router --config: the router enforces the ACL")):
        cfg = fill(load_template(f"{name}.json5"), common)
        if certs:
            cfg["transport"].update(_tls_listen(certs))
        files[name] = out / f"{name}.json5"
        _write_config(files[name], cfg, what)
    for ident, what in ([(w, "writer") for w in writers] + [(r, "reader") for r in readers]
                        + [(SERVER_USER, "the server behind the router")]):
        cfg = fill(load_template("client.json5"), {"CONNECT": connect, "USER": ident, "PASSWORD": pw[ident]})
        if certs:
            cfg["transport"].update(_tls_connect(certs, ident))
        fname = "server-client" if ident == SERVER_USER else ident
        files[fname] = out / f"{fname}.json5"
        _write_config(files[fname], cfg, f"identity {ident!r} ({what}), client mode")
    return {"passwords": pw, "files": files, "listen": listen, "connect": connect}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="folder for the configs, passwords and certificates")
    parser.add_argument("--listen", default=DEFAULT_ENDPOINT,
                        help=f"endpoint of the enforcing node, server or router (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", default=None, help="endpoint the clients connect to (default: --listen)")
    parser.add_argument("--reader", action="append", default=None, metavar="NAME",
                        help="a read-only identity, repeatable (default: reader)")
    parser.add_argument("--writer", action="append", default=None, metavar="NAME",
                        help="an identity that may change clouds, repeatable (default: writer)")
    parser.add_argument("--tls", action="store_true", help="mutual TLS (tls/ endpoints; certificates via openssl)")
    parser.add_argument("--tls-host", action="append", default=[], metavar="NAME_OR_IP",
                        help="another name / address the server certificate is valid for, repeatable")


def run(args: argparse.Namespace) -> int:
    try:
        r = secure_init(args.out, listen=args.listen, connect=args.connect, readers=tuple(args.reader or ("reader",)),
                        writers=tuple(args.writer or ("writer",)), tls=args.tls, tls_hosts=tuple(args.tls_host))
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"clearance secure-init: {exc}", file=sys.stderr)
        return 1
    for name, path in r["files"].items():
        print(f"{name:>14}: {path}")
    print(f"listen {r['listen']}, clients connect to {r['connect']}; passwords are in {r['files']['users']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return command_main("clearance secure-init", __doc__, add_arguments, run, argv)


if __name__ == "__main__":
    sys.exit(main())
