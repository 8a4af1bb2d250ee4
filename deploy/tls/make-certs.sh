#!/usr/bin/env bash
# Make the TLS material of a udwer deployment: a CA, a router certificate for HOSTNAME and IP (both in its
# subjectAltName, which Zenoh checks when a client connects with verify_name_on_connect), one client
# certificate per role (the router requires one: mTLS), fresh passwords, and ready-to-use Zenoh configs
# (router.json5, client-<role>.json5, credentials.txt) with absolute paths into OUTDIR.
#
#   deploy/tls/make-certs.sh HOSTNAME IP [OUTDIR]      (OUTDIR defaults to deploy/tls/out)
#
# Run it where OUTDIR is the path the files will have on every host (e.g. /etc/udwer/tls), then copy
# ca.pem with client-<role>.pem, client-<role>.key and client-<role>.json5 to the host of each role.
# Keep ca.key offline; router.key, credentials.txt and the client files are secrets too.
set -euo pipefail

usage() { echo "usage: $0 HOSTNAME IP [OUTDIR]" >&2; exit 2; }
[[ $# -eq 2 || $# -eq 3 ]] || usage
host=$1
ip=$2
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
templates="$here/../configs/tls"
out=${3:-"$here/out"}
roles=(learner actor expert operator observer)
days=825

[[ $host =~ ^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]] || { echo "$0: bad host name '$host'" >&2; exit 2; }
[[ $ip =~ ^[0-9]{1,3}(\.[0-9]{1,3}){3}$ || $ip =~ ^[0-9A-Fa-f:]+$ ]] || { echo "$0: bad IP '$ip'" >&2; exit 2; }
if [[ -e "$out/ca.key" ]]; then
  echo "$0: $out already holds a CA (ca.key); remove it or choose another OUTDIR" >&2
  exit 1
fi

umask 077
mkdir -p "$out"
out=$(cd "$out" && pwd)
[[ $out != *[\"\#\\]* ]] || { echo "$0: OUTDIR must not contain '\"', '#' or '\\'" >&2; exit 2; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:prime256v1 -out "$1" 2>/dev/null; }

# sign NAME CN EXTENSIONS: NAME.key and NAME.pem, signed by the CA.
sign() {
  newkey "$out/$1.key"
  openssl req -new -key "$out/$1.key" -subj "/CN=$2" -out "$work/$1.csr"
  printf '%s\n' "basicConstraints = critical, CA:FALSE" "keyUsage = critical, digitalSignature" \
    "subjectKeyIdentifier = hash" "authorityKeyIdentifier = keyid" "$3" > "$work/$1.ext"
  openssl x509 -req -in "$work/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -CAserial "$work/ca.srl" -days "$days" -sha256 -extfile "$work/$1.ext" -out "$out/$1.pem" 2>/dev/null
}

newkey "$out/ca.key"
printf '%s\n' "[req]" "distinguished_name = dn" "x509_extensions = ca" "[dn]" "[ca]" \
  "basicConstraints = critical, CA:TRUE, pathlen:0" "keyUsage = critical, keyCertSign, cRLSign" \
  "subjectKeyIdentifier = hash" > "$work/ca.cnf"
openssl req -new -x509 -key "$out/ca.key" -subj "/CN=udwer CA $host" -days "$days" -sha256 \
  -config "$work/ca.cnf" -out "$out/ca.pem"

sign router "$host" "extendedKeyUsage = serverAuth, clientAuth
subjectAltName = DNS:$host, IP:$ip"
for role in "${roles[@]}"; do
  sign "client-$role" "udwer-$role" "extendedKeyUsage = clientAuth"
done

# Fresh passwords replace the templates' change-me-<user>; relative file names become absolute.
: > "$out/credentials.txt"
edits=(-e "s#\"([A-Za-z0-9_.-]+\\.(pem|key|txt))\"#\"$out/\\1\"#g")
for user in router "${roles[@]}"; do
  password=$(openssl rand -hex 16)
  [[ $user == router ]] || echo "$user:$password" >> "$out/credentials.txt"
  edits+=(-e "s#change-me-$user\"#$password\"#g")
done
for template in "$templates"/*.json5; do
  sed -E "${edits[@]}" "$template" > "$out/$(basename "$template")"
done

echo "wrote the CA, router (CN and SAN $host, $ip) and client certificates, credentials and Zenoh configs to $out"
echo "router:  udwer router --listen tls/0.0.0.0:7447 --zenoh-config $out/router.json5"
echo "roles:   udwer <role> --connect tls/$host:7447 --zenoh-config $out/client-<role>.json5 ..."
