#!/usr/bin/env bash
# Make a throwaway CA and the certificates of a kcfed federation with openssl.
#
#   deploy/make-certs.sh OUTDIR [CLIENT_ID ...]
#
# Writes into OUTDIR (created, mode 700):
#   ca.pem, ca.key              the CA (keep ca.key offline; it signs everything below)
#   <name>.pem, <name>.key      for each name in $SERVERS (default "server"): a certificate with
#                               CN=<name> and subjectAltName IP:127.0.0.1 plus $SERVER_IPS and
#                               DNS:localhost plus $SERVER_DNS, usable to listen (serverAuth) and
#                               to connect under mutual TLS (clientAuth): servers and routers
#   <id>.pem, <id>.key          for each CLIENT_ID: a client certificate with CN=<id>, the name
#                               the access-control rules (--by cert_common_names) know it by
#
# Environment: SERVERS="server hub spoke1", SERVER_DNS="kcfed.example.org", SERVER_IPS="10.0.0.5",
# DAYS=365, BITS=2048. An existing ca.pem/ca.key in OUTDIR is reused, so certificates can be
# added later. Private keys are mode 600; never commit them (deploy/.gitignore refuses *.key).
set -euo pipefail

if [[ $# -lt 1 || $1 == -h || $1 == --help ]]; then
    sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
out=$1
shift
servers=${SERVERS:-server}
days=${DAYS:-365}
bits=${BITS:-2048}
command -v openssl >/dev/null || { echo "error: openssl not found" >&2; exit 1; }

mkdir -p "$out"
chmod 700 "$out"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

valid_name() {
    [[ $1 =~ ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$ ]] || {
        echo "error: '$1' is not a valid id (letters, digits, _ . -; at most 64)" >&2
        exit 1
    }
}

if [[ ! -f $out/ca.pem || ! -f $out/ca.key ]]; then
    openssl req -x509 -newkey "rsa:$bits" -nodes -sha256 -days "$days" \
        -keyout "$out/ca.key" -out "$out/ca.pem" -subj "/CN=kcfed federation CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>"$tmp/log" || { cat "$tmp/log" >&2; exit 1; }
    chmod 600 "$out/ca.key"
    chmod 644 "$out/ca.pem"
    echo "made CA $out/ca.pem"
fi

sign() {  # name extfile
    local name=$1 ext=$2
    openssl req -newkey "rsa:$bits" -nodes -sha256 -keyout "$out/$name.key" \
        -out "$tmp/$name.csr" -subj "/CN=$name" 2>"$tmp/log" || { cat "$tmp/log" >&2; exit 1; }
    openssl x509 -req -sha256 -days "$days" -in "$tmp/$name.csr" -CA "$out/ca.pem" \
        -CAkey "$out/ca.key" -CAcreateserial -CAserial "$tmp/ca.srl" -out "$out/$name.pem" \
        -extfile "$ext" 2>"$tmp/log" || { cat "$tmp/log" >&2; exit 1; }
    chmod 600 "$out/$name.key"
    chmod 644 "$out/$name.pem"
}

san="IP:127.0.0.1,DNS:localhost"
for ip in ${SERVER_IPS:-}; do san+=",IP:$ip"; done
for dns in ${SERVER_DNS:-}; do san+=",DNS:$dns"; done
for name in $servers; do
    valid_name "$name"
    cat >"$tmp/server.ext" <<EOF
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san,DNS:$name
EOF
    sign "$name" "$tmp/server.ext"
    echo "made $out/$name.pem (CN=$name, $san,DNS:$name)"
done

for id in "$@"; do
    valid_name "$id"
    cat >"$tmp/client.ext" <<EOF
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=clientAuth
subjectAltName=DNS:$id
EOF
    sign "$id" "$tmp/client.ext"
    echo "made $out/$id.pem (client CN=$id)"
done
