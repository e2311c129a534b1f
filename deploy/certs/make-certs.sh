#!/usr/bin/env bash
# Make the certificates of the secure PROPS profile (mutual TLS): a private CA, the router's
# server certificate, and one client certificate per identity. The router's access control
# (deploy/zenoh/router-secure.json5) authorizes clients by the common name (CN) of their
# certificate: CN=coordinator may publish policies and answer leases; a worker CN may ask for
# leases and submit results under its own id only (the CN, or <CN>-p<k> for its processes);
# CN=observer may read progress, events and status; CN=operator may also stop a run.
#
# Usage: make-certs.sh [options] OUT_DIR
#   --host NAME      a name or IP address clients use to reach the router; repeatable.
#                    localhost, 127.0.0.1 and props-router (the Kubernetes service) are always in.
#   --workers N      worker certificates worker-1.pem .. worker-N.pem, one per worker host (a CN
#                    is a worker id: two hosts must not share one). Then write the router's rules
#                    for the same CNs: python deploy/make-secure.py --workers N --out DIR.
#   --worker CN      a worker certificate of that CN (repeatable). Without --workers and --worker:
#                    worker.pem (CN worker), the one identity deploy/zenoh/router-secure.json5 names.
#   --observer       also make observer.pem (read-only: progress, events, status).
#   --operator       also make operator.pem (what the observer may, and stop runs).
#   --days N         validity in days (default 825).
#   --ca-dir DIR     sign with the CA in DIR (ca.pem, ca-key.pem) instead of making a new one, e.g.
#                    to add a worker identity later; the CA key is not copied into OUT_DIR (the
#                    router and coordinator certificates made alongside are valid too, or discard them).
#   --force          overwrite existing files in OUT_DIR.
#
# Writes into OUT_DIR (mode 0700; keys 0600):
#   ca.pem ca-key.pem              the CA (keep ca-key.pem offline; ca.pem goes everywhere)
#   router.pem router-key.pem      the router's server certificate (serverAuth, SANs above)
#   coordinator.pem coordinator-key.pem, <worker CN>.pem <worker CN>-key.pem, [observer.pem operator.pem ...]
#
# Each worker host installs its own <CN>.pem and <CN>-key.pem as worker.pem and worker-key.pem (the
# names deploy/zenoh/worker-secure.json5 reads); props-worker then takes its CN as its worker id.
#
# Example: deploy/certs/make-certs.sh --host router.lab.example --host 10.0.0.5 /etc/props/certs
set -euo pipefail

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; }

hosts=()
workers=()
n_workers=0
observer=0
operator=0
days=825
ca_dir=""
force=0
out=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --host) hosts+=("${2:?--host needs a value}"); shift 2 ;;
    --worker) workers+=("${2:?--worker needs a value}"); shift 2 ;;
    --workers) n_workers="${2:?--workers needs a value}"; shift 2
      [[ "$n_workers" =~ ^[1-9][0-9]{0,4}$ ]] || { echo "make-certs.sh: --workers N: N must be a number from 1" >&2; exit 2; } ;;
    --observer) observer=1; shift ;;
    --operator) operator=1; shift ;;
    --days) days="${2:?--days needs a value}"; shift 2 ;;
    --ca-dir) ca_dir="${2:?--ca-dir needs a value}"; shift 2 ;;
    --force) force=1; shift ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "make-certs.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    *) if [[ -n "$out" ]]; then echo "make-certs.sh: one OUT_DIR only" >&2; exit 2; fi; out="$1"; shift ;;
  esac
done
if [[ -z "$out" ]]; then usage >&2; exit 2; fi
named=("${workers[@]}")
for ((i = 1; i <= n_workers; i++)); do workers+=("worker-$i"); done
[[ ${#workers[@]} -gt 0 ]] || workers=(worker)
command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }

# A worker CN is its worker id (protocol/keys.py), with room for the "-p<k>" of its processes.
cn_ok='^[A-Za-z0-9_-]{1,61}$'
for cn in "${workers[@]}"; do
  [[ "$cn" =~ $cn_ok ]] || { echo "make-certs.sh: worker CN '$cn' must match $cn_ok (it is the worker id)" >&2; exit 2; }
  case "$cn" in coordinator|observer|operator|router|ca|props-router) echo "make-certs.sh: worker CN '$cn' is reserved" >&2; exit 2 ;; esac
done

mkdir -p "$out"
chmod 700 "$out"
if [[ $force -eq 0 ]]; then
  for f in router.pem coordinator.pem "${workers[@]/%/.pem}"; do
    if [[ -e "$out/$f" ]]; then echo "make-certs.sh: $out/$f exists (use --force to overwrite)" >&2; exit 1; fi
  done
fi
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# EC P-256 keys in PKCS#8 PEM: fast to make, accepted by rustls (zenoh's TLS).
newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [[ -n "$ca_dir" ]]; then
  [[ -f "$ca_dir/ca.pem" && -f "$ca_dir/ca-key.pem" ]] || { echo "make-certs.sh: no ca.pem/ca-key.pem in $ca_dir" >&2; exit 1; }
  # The CA key stays where it is; only the CA certificate is copied next to the new certificates.
  ca_key="$ca_dir/ca-key.pem"
  if [[ "$(cd "$ca_dir" && pwd)" != "$(cd "$out" && pwd)" ]]; then cp "$ca_dir/ca.pem" "$out/"; fi
else
  ca_key="$out/ca-key.pem"
  newkey "$out/ca-key.pem"
  cat > "$tmp/ca.cnf" <<CNF
[req]
distinguished_name = dn
x509_extensions = v3_ca
prompt = no
[dn]
O = PROPS
CN = PROPS CA
[v3_ca]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
CNF
  openssl req -new -x509 -config "$tmp/ca.cnf" -key "$out/ca-key.pem" -sha256 -days "$days" -out "$out/ca.pem"
fi

# sign NAME CN EKU SAN: NAME.pem / NAME-key.pem signed by the CA.
sign() {
  local name="$1" cn="$2" eku="$3" san="$4"
  newkey "$out/$name-key.pem"
  openssl req -new -key "$out/$name-key.pem" -subj "/O=PROPS/CN=$cn" -out "$tmp/$name.csr" 2>/dev/null
  cat > "$tmp/$name.ext" <<EXT
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = $eku
subjectAltName = $san
authorityKeyIdentifier = keyid
subjectKeyIdentifier = hash
EXT
  openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$ca_key" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -sha256 -days "$days" -extfile "$tmp/$name.ext" -out "$out/$name.pem" 2>/dev/null
  openssl verify -CAfile "$out/ca.pem" "$out/$name.pem" >/dev/null
  chmod 600 "$out/$name-key.pem"
  chmod 644 "$out/$name.pem"
}

san="DNS:localhost,IP:127.0.0.1,DNS:props-router"
for h in "${hosts[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then san+=",IP:$h"; else san+=",DNS:$h"; fi
done
sign router props-router serverAuth "$san"
sign coordinator coordinator clientAuth "DNS:coordinator"
for cn in "${workers[@]}"; do sign "$cn" "$cn" clientAuth "DNS:$cn"; done
if [[ $observer -eq 1 ]]; then sign observer observer clientAuth "DNS:observer"; fi
if [[ $operator -eq 1 ]]; then sign operator operator clientAuth "DNS:operator"; fi
chmod 644 "$out/ca.pem"
[[ -f "$out/ca-key.pem" ]] && chmod 600 "$out/ca-key.pem"

echo "certificates in $out:"
for f in "$out"/*.pem; do
  case "$f" in *-key.pem) continue ;; esac
  printf '  %-28s %s\n' "$(basename "$f")" "$(openssl x509 -in "$f" -noout -subject | sed 's/^subject=//')"
done
echo "router SANs: $san"
if [[ "${workers[*]}" != "worker" ]]; then
  args=""
  if [[ $n_workers -gt 0 ]]; then args+=" --workers $n_workers"; fi
  for cn in "${named[@]}"; do args+=" --worker $cn"; done
  echo "the router's access control must name these worker CNs: python deploy/make-secure.py$args --out DIR"
fi
