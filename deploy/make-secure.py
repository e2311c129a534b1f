#!/usr/bin/env python3
"""Write the secure profile's per-worker files for a set of worker identities: the router's access
control (zenoh/router-secure.json5) and the Kubernetes worker Deployments (k8s/secure/workers.yaml).

On the secure profile a worker id is bound to a certificate: the worker whose certificate's common
name (CN) is `worker-3` may ask for leases, submit results and hold its token only under the ids
`worker-3` and `worker-3-p<k>` (props-worker --id worker-3 --procs N names its processes so), on
the per-worker keys props/<run>/lease/<id>, props/<run>/submit/<id> and props/<run>/alive/worker/<id>.
Zenoh's access control has no rule templates, so each identity gets rules of its own: this script
writes them for every worker CN, next to the rules of the coordinator, observer and operator.

    python deploy/make-secure.py --workers 8 --out ./site    # CNs worker-1 .. worker-8
    python deploy/make-secure.py --worker gpu-a --worker gpu-b --out ./site
    python deploy/make-secure.py                            # deploy/'s own files: the one CN "worker"
    python deploy/make-secure.py --check                    # exit 1 if deploy/'s files are not that

Make the certificates of the same CNs with deploy/certs/make-certs.sh (--workers N or --worker CN).
After rewriting deploy/zenoh/router-secure.json5, run deploy/k8s/make-configmap.py (the ConfigMap
holds the profiles byte for byte).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_WORKERS = ["worker"]  # what deploy/ ships: one worker identity (make-certs.sh's default), one host
CN = re.compile(r"^[A-Za-z0-9_-]{1,61}$")  # a worker id (protocol/keys.py), room for "-p<k>" after it
RESERVED = {"coordinator", "observer", "operator", "router", "ca", "props-router"}
PROCESS = "-p"  # props-worker --procs N: processes <id>-p0 .. <id>-p(N-1)

# Keys, as protocol/keys.py names them (docs/protocol.md).
PUBLISHED = ["props/*/policy", "props/*/progress", "props/*/events", "props/*/certificate"]
READ_BY_ALL = ["props/*/policy", "props/*/status"]  # queryables any worker may ask
SERVED = ["props/*/lease", "props/*/lease/*", "props/*/submit", "props/*/submit/*", *READ_BY_ALL, "props/*/stop"]
# The unkeyed props/*/lease and props/*/submit take any id: on this profile no client may query them
# (the coordinator still declares them, for the plain profile; the router keeps them to itself).
ASKED_OF_COORDINATOR = ["props/*/lease/*", "props/*/submit/*", *READ_BY_ALL, "props/*/stop"]
# What the coordinator keeps of progress, events and certificates for a reader that joins late
# (protocol/bus.py publisher(kept=)): zenoh.ext's cache, a queryable and a liveliness token under
# <key>/@adv/..., which no wildcard of the keys above reaches (@adv is a verbatim chunk).
HISTORY = ["props/*/progress/@adv/**", "props/*/events/@adv/**", "props/*/certificate/@adv/**"]


def rule(rid: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def own_keys(cn: str, kinds: tuple[str, ...]) -> list[str]:
    """The keys of CN `cn` and of its processes `<cn>-p<k>`, for each kind of per-worker key."""
    return [f"props/*/{kind}/{cn}{tail}" for kind in kinds for tail in ("", f"{PROCESS}$*")]


def check_workers(cns: list[str]) -> list[str]:
    """The worker CNs, refused when one is no worker id, reserved, repeated, or would own another's ids."""
    if not cns:
        raise ValueError("no worker identity: give --workers N or --worker CN")
    for cn in cns:
        if not CN.match(cn):
            raise ValueError(f"worker CN {cn!r}: use 1-61 characters from A-Z a-z 0-9 _ - (it is also the worker id)")
        if cn in RESERVED:
            raise ValueError(f"worker CN {cn!r} is reserved")
    if len(set(cns)) != len(cns):
        raise ValueError(f"a worker CN is given twice: {sorted(c for c in cns if cns.count(c) > 1)}")
    for a in cns:
        for b in cns:
            if a != b and b.startswith(a + PROCESS):
                raise ValueError(f"worker CN {b!r} starts with {a + PROCESS!r}: the ids of {a!r}'s processes would be its")
    return cns


def access_control(workers: list[str]) -> dict:
    """The router's access_control section: everything denied but what each identity needs."""
    shared = [
        # ---- coordinator ----
        rule("coordinator-publish", "ingress", ["put"], PUBLISHED),
        rule("coordinator-serve", "ingress", ["declare_queryable", "reply"], SERVED),
        rule("coordinator-presence", "ingress", ["liveliness_token"], ["props/*/alive/coordinator"]),
        rule("coordinator-watch-workers", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], ["props/*/alive/worker/**"]),
        rule("coordinator-receive", "egress", ["query"], ASKED_OF_COORDINATOR),
        rule("coordinator-receive-workers", "egress", ["liveliness_token"], ["props/*/alive/worker/**"]),
        rule("coordinator-matching", "egress", ["declare_subscriber"], PUBLISHED),  # its publishers see who listens
        rule("coordinator-history", "ingress", ["declare_queryable", "reply", "liveliness_token"], HISTORY),
        rule("coordinator-history-replies", "ingress", ["reply"], PUBLISHED),  # a kept sample is answered on its own key
        rule("coordinator-history-asked", "egress", ["query", "declare_liveliness_subscriber"], HISTORY),
        # ---- every worker ----
        rule("worker-ask", "ingress", ["query"], READ_BY_ALL),
        rule("worker-pushes", "ingress", ["declare_subscriber"], ["props/*/policy"]),
        rule("worker-find-coordinator", "ingress", ["liveliness_query", "declare_liveliness_subscriber"], ["props/*/alive/coordinator"]),
        rule("worker-receive", "egress", ["reply", "declare_queryable"], READ_BY_ALL),
        rule("worker-receive-pushes", "egress", ["put"], ["props/*/policy"]),
        rule("worker-receive-coordinator", "egress", ["liveliness_token"], ["props/*/alive/coordinator"]),
        # ---- observer and operator: read ----
        rule("observer-subscribe", "ingress", ["declare_subscriber"], PUBLISHED),
        rule("observer-query", "ingress", ["query"], READ_BY_ALL),
        rule("observer-presence", "ingress", ["liveliness_query", "declare_liveliness_subscriber"], ["props/*/alive/**"]),
        rule("observer-receive", "egress", ["put"], PUBLISHED),
        rule("observer-receive-replies", "egress", ["reply", "declare_queryable"], READ_BY_ALL),
        rule("observer-receive-presence", "egress", ["liveliness_token"], ["props/*/alive/**"]),
        rule("observer-history", "ingress", ["query", "liveliness_query", "declare_liveliness_subscriber"], HISTORY),
        rule("observer-receive-history", "egress", ["reply", "declare_queryable", "liveliness_token"], HISTORY),
        rule("observer-receive-kept", "egress", ["reply"], PUBLISHED),
        # ---- operator: stop a run ----
        rule("operator-stop", "ingress", ["query"], ["props/*/stop"]),
        rule("operator-receive-stop", "egress", ["reply"], ["props/*/stop"]),
    ]
    own = []
    for cn in workers:
        own += [
            rule(f"worker:{cn}:ask", "ingress", ["query"], own_keys(cn, ("lease", "submit"))),
            rule(f"worker:{cn}:answers", "egress", ["reply"], own_keys(cn, ("lease", "submit"))),
            rule(f"worker:{cn}:token", "ingress", ["liveliness_token"], own_keys(cn, ("alive/worker",))),
        ]
    subjects = [
        {"id": "coordinator", "cert_common_names": ["coordinator"]},
        {"id": "observer", "cert_common_names": ["observer"]},
        {"id": "operator", "cert_common_names": ["operator"]},
        *({"id": f"worker:{cn}", "cert_common_names": [cn]} for cn in workers),
    ]
    policies = [
        {"id": "coordinator", "subjects": ["coordinator"], "rules": [r["id"] for r in shared if r["id"].startswith("coordinator-")]},
        {"id": "workers", "subjects": [f"worker:{cn}" for cn in workers], "rules": [r["id"] for r in shared if r["id"].startswith("worker-")]},
        {"id": "readers", "subjects": ["observer", "operator"], "rules": [r["id"] for r in shared if r["id"].startswith("observer-")]},
        {"id": "operator", "subjects": ["operator"], "rules": [r["id"] for r in shared if r["id"].startswith("operator-")]},
        *({"id": f"worker:{cn}", "subjects": [f"worker:{cn}"], "rules": [f"worker:{cn}:{k}" for k in ("ask", "answers", "token")]}
          for cn in workers),
    ]
    return {"enabled": True, "default_permission": "deny", "rules": shared + own, "subjects": subjects, "policies": policies}


ROUTER_HEAD = """\
// PROPS router, secure profile: mutual TLS and access control by certificate common name (CN).
// Generated by deploy/make-secure.py for the worker CNs {workers}: to change them, rerun it
// (python deploy/make-secure.py --workers N, or --worker CN ...), never edit the rules by hand.
//
// Every client must present a certificate signed by the PROPS CA (deploy/certs/make-certs.sh);
// the router then authorizes it by the certificate's CN:
//   coordinator  publishes policy, progress, events, certificate; answers lease, submit, policy,
//                status and stop queries; holds props/*/alive/coordinator; keeps the last progress,
//                events and certificates for readers that join late (props/*/<key>/@adv/**)
//   <worker CN>  asks for leases and submits results on its own keys only, props/<run>/lease/<id>
//                and props/<run>/submit/<id>, holds props/<run>/alive/worker/<id>, where <id> is its
//                CN or <CN>-p<k> (props-worker --id <CN> --procs N); asks for policies and status
//   observer     reads progress, events, policy, certificate and status (dashboards, watch),
//                and what the coordinator kept of them
//   operator     what the observer may, and stop a run (props/<run>/stop: props-coord stop, the
//                dashboard's stop button)
// Anything else is denied (default_permission: "deny"), in both directions: a worker cannot
// publish, answer a query, pose as the coordinator, or ask or submit under another worker's id.
//
// Run it with zenohd (zenohd -c router-secure.json5), props-coord router --zenoh-config
// router-secure.json5, or as the coordinator's own router (props-coord start --listen tls/...).
// Certificate paths are where the systemd units and Kubernetes manifests put them.
{{
  mode: "router",
  listen: {{ endpoints: ["tls/0.0.0.0:7447"] }},
  scouting: {{
    multicast: {{ enabled: false }},
    gossip: {{ enabled: false }},
  }},
  transport: {{
    link: {{
      // Plain tcp is refused: only TLS links are accepted or opened.
      protocols: ["tls"],
      tls: {{
        root_ca_certificate: "/etc/props/certs/ca.pem",
        listen_certificate: "/etc/props/certs/router.pem",
        listen_private_key: "/etc/props/certs/router-key.pem",
        // Mutual TLS: a client without a certificate signed by the CA cannot open a session.
        enable_mtls: true,
      }},
    }},
  }},
  // The admin space would let anyone read the router's state: off.
  adminspace: {{ enabled: false }},
  access_control: {{
    enabled: true,
    default_permission: "deny",
"""

GROUPS = [("coordinator-", "coordinator"), ("worker-", "every worker"), ("observer-", "observer and operator: read"),
          ("operator-", "operator: stop a run"), ("worker:", "each worker: its own keys only")]


def _line(obj: dict) -> str:
    """One rule, subject or policy per line; a long list of keys or rules on a line of its own."""
    text = json.dumps(obj, separators=(", ", ": "))
    if len(text) <= 150:
        return text
    last = next(k for k in ("key_exprs", "rules", "subjects") if k in obj)
    head = json.dumps({k: v for k, v in obj.items() if k != last}, separators=(", ", ": "))[:-1]
    return f"{head},\n        {json.dumps(last)}: {json.dumps(obj[last])}}}"


def render_router(workers: list[str]) -> str:
    acl = access_control(workers)
    out = [ROUTER_HEAD.format(workers=", ".join(workers))]
    out.append("    rules: [\n")
    seen = None
    for r in acl["rules"]:
        group = next(title for prefix, title in GROUPS if r["id"].startswith(prefix))
        if group != seen:
            out.append(f"      // ---- {group} ----\n")
            seen = group
        out.append(f"      {_line(r)},\n")
    out.append("    ],\n    subjects: [\n")
    out.extend(f"      {_line(s)},\n" for s in acl["subjects"])
    out.append("    ],\n    policies: [\n")
    out.extend(f"      {_line(p)},\n" for p in acl["policies"])
    out.append("    ],\n  },\n}\n")
    return "".join(out)


WORKER_HEAD = """\
# Generated by deploy/make-secure.py for the worker CNs {workers}: rerun it to change them.
# Secure profile: one Deployment per worker identity (replicas 1: a second pod would share its
# ids; scale by adding identities, not replicas), each mounting only its own
# certificate and key (from the Secret props-certs, as worker.pem and worker-key.pem, the names
# worker-secure.json5 reads) and running props-worker --id <its CN>: the router lets that
# certificate ask and submit only under that id (deploy/zenoh/router-secure.json5).
"""


def render_workers(workers: list[str]) -> str:
    names = [f"props-worker-{i}" for i in range(1, len(workers) + 1)]  # the CN is in a label (a CN need not be a DNS name)
    docs = []
    for cn, name in zip(workers, names):
        docs.append(f"""\
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {name}
  labels:
    app.kubernetes.io/name: props-worker
    props.io/worker: {json.dumps(cn)}
spec:
  replicas: 1
  strategy: {{type: Recreate}}  # never two pods of one identity, not even while rolling out
  selector:
    matchLabels:
      app.kubernetes.io/name: props-worker
      props.io/worker: {json.dumps(cn)}
  template:
    metadata:
      labels:
        app.kubernetes.io/name: props-worker
        props.io/worker: {json.dumps(cn)}
    spec:
      # SIGTERM: the worker finishes its submission attempt and leaves; leases in flight are reissued.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: worker
          image: props-worker
          env:
            - name: PROPS_ROUTER
              value: tls/props-router:7447
            - name: PROPS_ZENOH_CONFIG
              value: /etc/props/zenoh/worker-secure.json5
            - name: PROPS_WORKER_ID
              value: {json.dumps(cn)}
            - name: PROPS_PROCS
              value: "1"
          args: ["--connect", "$(PROPS_ROUTER)", "--id", "$(PROPS_WORKER_ID)", "--procs", "$(PROPS_PROCS)", "--zenoh-config", "$(PROPS_ZENOH_CONFIG)"]
          resources:
            requests: {{cpu: "1", memory: 512Mi}}
            limits: {{memory: 2Gi}}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {{drop: ["ALL"]}}
          volumeMounts:
            - name: zenoh-config
              mountPath: /etc/props/zenoh
              readOnly: true
            - name: certs
              mountPath: /etc/props/certs
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: zenoh-config
          configMap:
            name: props-zenoh
        - name: certs
          secret:
            secretName: props-certs
            defaultMode: 0440
            items:
              - {{key: ca.pem, path: ca.pem}}
              - {{key: {cn}.pem, path: worker.pem}}
              - {{key: {cn}-key.pem, path: worker-key.pem}}
        - name: tmp
          emptyDir: {{}}
""")
    return WORKER_HEAD.format(workers=", ".join(workers)) + "---\n".join(docs)


def outputs(workers: list[str], root: Path) -> dict[Path, str]:
    check_workers(workers)
    return {root / "zenoh" / "router-secure.json5": render_router(workers),
            root / "k8s" / "secure" / "workers.yaml": render_workers(workers)}


def worker_cns(n: int | None, named: list[str]) -> list[str]:
    return [f"worker-{i}" for i in range(1, (n or 0) + 1)] + list(named)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", type=int, metavar="N", help="worker CNs worker-1 .. worker-N")
    p.add_argument("--worker", action="append", default=[], metavar="CN", help="a worker CN (repeatable; "
                   "without --workers and --worker: the one CN 'worker')")
    p.add_argument("--out", type=Path, default=HERE, metavar="DIR", help="write DIR/zenoh/router-secure.json5 and "
                   "DIR/k8s/secure/workers.yaml (default: deploy/ itself)")
    p.add_argument("--check", action="store_true", help="exit 1 if the files in --out differ from what would be written")
    args = p.parse_args(argv)
    if args.workers is not None and args.workers < 1:
        p.error("--workers N: N must be at least 1")
    cns = worker_cns(args.workers, args.worker) if args.workers is not None or args.worker else DEFAULT_WORKERS
    try:
        files = outputs(cns, args.out)
    except ValueError as e:
        print(f"make-secure.py: {e}", file=sys.stderr)
        return 2
    if args.check:
        stale = [str(path) for path, text in files.items() if not path.is_file() or path.read_text() != text]
        if stale:
            print(f"out of date: {', '.join(stale)}: run python deploy/make-secure.py", file=sys.stderr)
            return 1
        return 0
    for path, text in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")
    if args.out.resolve() == HERE:
        print("now run: python deploy/k8s/make-configmap.py")
    return 0


if __name__ == "__main__":
    sys.exit(main())
