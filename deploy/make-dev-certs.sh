#!/usr/bin/env bash
# Development certificates for microforce's TLS and mutual-TLS router configs.
#
#   deploy/make-dev-certs.sh [-o DIR] [--router-name NAME]... [--listen-name CN=NAME]...
#                            [--days N] [CLIENT_CN...]
#
# Writes into DIR (default ./certs):
#   ca.pem, ca.key                   a throw-away certificate authority
#   router.pem, router.key           the router's certificate, valid for every --router-name
#                                    (an IP address or a DNS name; default: localhost, 127.0.0.1)
#   <cn>.pem, <cn>.key               one client certificate per CLIENT_CN (default: acquisition
#                                    estimator recorder viewer operator controller); the CN is
#                                    what deploy/router-acl-mtls.json5 matches (cert_common_names)
# --listen-name CN=NAME: CN's certificate also serves a listener dialled at NAME (a peer of
# the direct topology: the estimator, deploy/peer-estimator-acl-mtls.json5), repeatable.
# Keys are written 0600. These are for development and tests: a real lab keeps its CA key
# offline and issues certificates with its own process.
set -euo pipefail

out=certs
days=30
names=()
clients=()
declare -A listen_names=()
while (($#)); do
  case "$1" in
    -o|--out) out="$2"; shift 2 ;;
    --router-name) names+=("$2"); shift 2 ;;
    --listen-name)
      [[ "$2" == *=* ]] || { echo "make-dev-certs.sh: error: --listen-name needs CN=NAME" >&2; exit 2; }
      listen_names["${2%%=*}"]+="${2#*=} "; shift 2 ;;
    --days) days="$2"; shift 2 ;;
    -h|--help) sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "make-dev-certs.sh: error: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) clients+=("$1"); shift ;;
  esac
done
((${#names[@]})) || names=(localhost 127.0.0.1)
((${#clients[@]})) || clients=(acquisition estimator recorder viewer operator controller)
command -v openssl >/dev/null || { echo "make-dev-certs.sh: error: openssl not found" >&2; exit 2; }

mkdir -p "$out"
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

alt_names() {  # alt_names NAME...: a subjectAltName value
  local out=""
  for name in "$@"; do
    if [[ "$name" =~ ^[0-9.]+$ || "$name" == *:* ]]; then out+="IP:$name,"; else out+="DNS:$name,"; fi
  done
  echo "${out%,}"
}
san="$(alt_names "${names[@]}")"

# The CA: a self-signed EC P-256 root (rustls, under Zenoh, accepts ECDSA and RSA).
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
  -subj "/CN=microforce development CA" -keyout "$out/ca.key" -out "$out/ca.pem" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  2>/dev/null

issue() {  # issue NAME CN SAN EKU
  local name="$1" cn="$2" alt="$3" eku="$4"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$cn" \
    -keyout "$out/$name.key" -out "$tmp/$name.csr" 2>/dev/null
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=$eku"
    echo "subjectAltName=$alt"
  } >"$tmp/$name.ext"
  openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -CAserial "$tmp/ca.srl" -days "$days" -extfile "$tmp/$name.ext" \
    -out "$out/$name.pem" 2>/dev/null
}

issue router "${names[0]}" "$san" serverAuth
for cn in "${!listen_names[@]}"; do
  [[ " ${clients[*]} " == *" $cn "* ]] || clients+=("$cn")
done
for cn in "${clients[@]}"; do
  [[ "$cn" =~ ^[A-Za-z0-9._-]+$ ]] || { echo "make-dev-certs.sh: error: bad CN $cn" >&2; exit 2; }
  if [[ -n "${listen_names[$cn]:-}" ]]; then
    # shellcheck disable=SC2086  # the names are one word each
    issue "$cn" "$cn" "DNS:$cn,$(alt_names ${listen_names[$cn]})" "serverAuth,clientAuth"
  else
    issue "$cn" "$cn" "DNS:$cn" clientAuth
  fi
done
chmod 0644 "$out"/*.pem
echo "make-dev-certs.sh: wrote CA, router (${names[*]}) and clients (${clients[*]}) to $out"
