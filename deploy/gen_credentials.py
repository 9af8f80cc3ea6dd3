"""Generate the deployment's Zenoh identities: the router's usrpwd dictionary, one env file per
service, and (``--tls``, when openssl is installed) a CA with router and per-service client certificates.

Why a script: the access-control policy (deploy/zenoh/router.json5) is only as good as the secrets
behind the usernames, so they are random, per deployment, never committed (deploy/secrets/ is
git-ignored), and re-running keeps existing passwords unless ``--force``.

    python deploy/gen_credentials.py            # deploy/secrets/{credentials.txt,<user>.env}
    python deploy/gen_credentials.py --tls      # also deploy/secrets/tls/*.pem
"""
from __future__ import annotations

import argparse
import logging
import secrets
import shutil
import subprocess
from pathlib import Path

log = logging.getLogger("gen_credentials")

HERE = Path(__file__).resolve().parent
DEFAULT_USERS = ("camera", "pose2d", "motion", "shield", "viewer", "observer")
DICTIONARY = "credentials.txt"


def read_dictionary(path: Path) -> dict[str, str]:
    """Parse ``user:password`` lines (the format zenoh's usrpwd dictionary_file expects)."""
    out: dict[str, str] = {}
    if not path.exists():
        return out
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user or not pw:
            raise ValueError(f"{path}:{n}: expected 'user:password'")
        out[user] = pw
    return out


def new_password() -> str:
    # token_urlsafe uses [A-Za-z0-9_-]: never ':' (the dictionary separator) nor whitespace.
    return secrets.token_urlsafe(24)


def _write_private(path: Path, text: str) -> None:
    path.write_text(text)
    path.chmod(0o600)


def write_credentials(out: Path, users: list[str], force: bool = False) -> dict[str, str]:
    """Write the dictionary and ``<user>.env`` (HRC_ZENOH_USER / HRC_ZENOH_PASSWORD); return user->password."""
    out.mkdir(parents=True, exist_ok=True)
    known = {} if force else read_dictionary(out / DICTIONARY)
    creds = {u: known.get(u) or new_password() for u in users}
    for u in users:
        if not u or ":" in u or any(c.isspace() for c in u):
            raise ValueError(f"invalid user name {u!r}")
    _write_private(out / DICTIONARY, "".join(f"{u}:{p}\n" for u, p in creds.items()))
    for u, p in creds.items():
        _write_private(out / f"{u}.env", f"HRC_ZENOH_USER={u}\nHRC_ZENOH_PASSWORD={p}\n")
    log.info("wrote %s and %d env files in %s (%s)", DICTIONARY, len(creds), out,
             "new passwords" if force else "existing passwords kept")
    return creds


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def write_tls(out: Path, users: list[str], router_names: list[str], days: int = 825) -> bool:
    """CA + router certificate (SAN = router_names) + a client certificate per user (CN = user, which
    the ACL can match with ``cert_common_names``). Returns False when openssl is missing."""
    if shutil.which("openssl") is None:
        log.warning("openssl not found: no TLS certificates written")
        return False
    tls = out / "tls"
    tls.mkdir(parents=True, exist_ok=True)
    ca_key, ca = tls / "ca.key", tls / "ca.pem"
    if not ca.exists():
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(ca_key), "-out", str(ca), "-days", str(days), "-subj", "/CN=hrc-zenoh-ca")
    san = ",".join(f"IP:{n}" if n.replace(".", "").isdigit() else f"DNS:{n}" for n in router_names)
    for name, alt in [("router", san)] + [(u, f"DNS:{u}") for u in users]:
        key, csr, crt, ext = (tls / f"{name}.key", tls / f"{name}.csr", tls / f"{name}.pem", tls / f"{name}.ext")
        ext.write_text(f"subjectAltName={alt}\n")
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
                 "-out", str(crt), "-days", str(days), "-extfile", str(ext))
        csr.unlink()
        ext.unlink()
    for p in tls.glob("*.key"):
        p.chmod(0o600)
    log.info("wrote TLS CA, router certificate (%s) and %d client certificates in %s", san, len(users), tls)
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE / "secrets")
    p.add_argument("--users", default=",".join(DEFAULT_USERS), help="comma-separated identities")
    p.add_argument("--force", action="store_true", help="replace existing passwords")
    p.add_argument("--tls", action="store_true", help="also write a CA and certificates (needs openssl)")
    p.add_argument("--router-names", default="zenoh,localhost,127.0.0.1", help="router certificate SANs")
    ns = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    users = [u.strip() for u in ns.users.split(",") if u.strip()]
    write_credentials(ns.out, users, ns.force)
    if ns.tls:
        write_tls(ns.out, users, [n.strip() for n in ns.router_names.split(",") if n.strip()])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
