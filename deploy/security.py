"""Who may publish what (the router's Zenoh access control), and `isac-ota certs` (a test CA).

Every process of a secured run connects to the router with its own certificate (mutual TLS); the
certificate's common name is the process's name (bs, air, agent-0-4, launcher, recorder).  The router
matches it (``cert_common_names``) and lets it *put* only on its own keys (``publish_keys``); every
other put into the run's key space is dropped at the router, and sessions without a certificate of
the run's CA never get a link.  docs/security.md has the threat model.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

from isac_ota.protocol import keys

# messages a process of the run needs besides its own puts (subscribing, liveliness, the clock queries)
_READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query", "reply",
                  "declare_queryable"]


def publish_keys(name: str, run: str = "*", prefix: str = keys.DEFAULT_PREFIX) -> tuple[list[str], list[str]]:
    """(put key expressions, liveliness token key expressions) the process ``name`` may declare."""
    root = f"{prefix}/{run}"
    uavs = None
    if name in ("air", "bs"):
        role, alive = name, [f"{root}/alive/{name}/{name}"]
    elif name.startswith("agent-"):
        lo, _, hi = name[6:].partition("-")
        role, uavs = "agent", list(range(int(lo), int(hi or lo) + 1))
        alive = [f"{root}/alive/agent/{name}"] + [f"{root}/alive/uav/{n}" for n in uavs]
    elif name == "launcher":
        role, alive = name, []
    elif name == "recorder":
        role, alive = name, [f"{root}/alive/recorder/*"]
    else:
        raise ValueError(f"no keys for process {name!r}")
    # the frames it sends: its rows of the key space (keys.KEY_SPACE sent_by), its own DIAG and LOG
    return [f"{root}/{p}" for p in keys.published_paths(role, uavs=uavs, process=name)], alive


def access_control(names, run: str = "*", prefix: str = keys.DEFAULT_PREFIX) -> dict:
    """The router's ``access_control`` block: deny by default; each named process (its certificate's
    CN) may read the run and put only on ``publish_keys``; what the router forwards out is allowed."""
    root = f"{prefix}/{run}"
    names = sorted(names)
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"], "messages": _READ_MESSAGES,
         "key_exprs": [f"{root}/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "liveliness_token"], "key_exprs": [f"{root}/**"]},
    ]
    subjects = [{"id": f"cn-{n}", "cert_common_names": [n]} for n in names]
    policies = [{"id": "members", "rules": ["read", "deliver"], "subjects": [s["id"] for s in subjects]}]
    for n in names:
        puts, alive = publish_keys(n, run, prefix)
        ids = []
        if puts:
            rules.append({"id": f"put-{n}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                          "key_exprs": puts})
            ids.append(f"put-{n}")
        if alive:
            rules.append({"id": f"alive-{n}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": alive})
            ids.append(f"alive-{n}")
        if ids:
            policies.append({"id": f"own-{n}", "rules": ids, "subjects": [f"cn-{n}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---------------------------------------------------------------------------------- certificates

def make_certs(out: str, names, days: int = 30, ca_name: str = "isac-ota test CA", sans: dict | None = None) -> dict:
    """A test CA and one certificate + key per name (CN = name, SAN = name, localhost, 127.0.0.1 and
    ``sans[name]``: the addresses a client dials, for the router) under ``out``: ca.pem, ca.key,
    <name>.pem, <name>.key.  The openssl command-line tool (the `cryptography` package is not in this
    project's dependencies)."""
    import ipaddress

    if shutil.which("openssl") is None:
        raise RuntimeError("the openssl command is needed (apt-get install openssl)")
    os.makedirs(out, exist_ok=True)
    ca_pem, ca_key = os.path.join(out, "ca.pem"), os.path.join(out, "ca.key")

    def sh(*argv, cwd=out):
        p = subprocess.run(["openssl", *argv], cwd=cwd, capture_output=True, text=True)
        if p.returncode:
            raise RuntimeError(f"openssl {' '.join(argv[:2])}: {p.stderr.strip()[-400:]}")

    sh("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", ca_key,
       "-out", ca_pem, "-days", str(days), "-subj", f"/CN={ca_name}",
       "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    made = {"ca": ca_pem}
    for n in names:
        key, csr, pem = (os.path.join(out, f"{n}.{ext}") for ext in ("key", "csr", "pem"))
        ext = os.path.join(out, f"{n}.ext")
        with open(ext, "w") as fh:
            alt = [f"DNS:{n}", "DNS:localhost", "IP:127.0.0.1"]
            for a in (sans or {}).get(n, []):
                try:
                    alt.append(f"IP:{ipaddress.ip_address(a)}")
                except ValueError:
                    alt.append(f"DNS:{a}")
            fh.write(f"subjectAltName={','.join(dict.fromkeys(alt))}\n"
                     "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
                     "extendedKeyUsage=serverAuth,clientAuth\n")
        sh("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", key,
           "-out", csr, "-subj", f"/CN={n}")
        sh("x509", "-req", "-in", csr, "-CA", ca_pem, "-CAkey", ca_key, "-CAcreateserial", "-out", pem,
           "-days", str(days), "-extfile", ext)
        for p in (csr, ext):
            os.remove(p)
        os.chmod(key, 0o600)
        made[n] = pem
    os.chmod(ca_key, 0o600)
    return made


def _endpoint_host(ep: str) -> str:
    """tls/10.0.0.1:7447 -> 10.0.0.1 ([v6] too)."""
    addr = ep.split("/", 1)[-1].split("#")[0]
    host = addr.rsplit(":", 1)[0]
    return host.strip("[]")


def add_arguments(p) -> None:
    p.add_argument("--out", required=True, metavar="DIR", help="directory for ca.pem and <name>.pem/.key")
    p.add_argument("--topology", metavar="T.toml", help="one certificate per process of this deployment (+ router)")
    p.add_argument("--names", default="", metavar="A,B,...",
                   help="certificate names (default with no topology: launcher,air,bs,recorder,router,agent-0-9)")
    p.add_argument("--days", type=int, default=30, help="validity of the certificates in days")


def run(args) -> int:
    names = [n.strip() for n in args.names.split(",") if n.strip()]
    sans: dict = {}
    if args.topology:
        from deploy.topology import Deployment

        dep = Deployment.load(args.topology)
        names += sorted(dep.senders()) + ["router"]
        sans["router"] = [_endpoint_host(e) for e in dep.router + dep.router_listen]
    if not names:
        names = ["launcher", "air", "bs", "recorder", "router", "agent-0-9"]
    names = sorted(set(names))
    try:
        made = make_certs(args.out, names, days=args.days, sans=sans)
    except RuntimeError as exc:
        print(f"isac-ota certs: {exc}", file=sys.stderr)
        return 1
    print(f"isac-ota certs: test CA {made['ca']} and {len(names)} certificates in {args.out}: {', '.join(names)}")
    print("  (a test CA: its key sits beside it; for a real lab keep the CA key off the hosts)")
    return 0
