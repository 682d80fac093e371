#!/usr/bin/env bash
# Make a self-signed CA and certificates for Zenoh TLS (weaksight deploy/tls/).
#
#   deploy/tls/make-certs.sh [OUT_DIR] [NAME_OR_IP ...]
#
# OUT_DIR (default ./certs) gets:
#   ca.pem, ca.key          the certificate authority: ca.pem goes to every host, keep ca.key offline
#   router.pem, router.key  the router's certificate; its names: localhost, 127.0.0.1 and NAME_OR_IP ...
#   client.pem, client.key  a generic client certificate (CN weaksight-client), for tls/router.json5 with mTLS
#   <identity>.pem/.key     one client identity per participant, CN = the identity, for mutual TLS and the
#                           routers' access control (deploy/multi-host/): bridge segmenter recognizer labeler
#                           trainer annotator operator viewer (IDENTITIES="..." to choose others)
# Clients verify the router's name against the endpoint they connect to, so list every name and IP
# address the router is reached by, e.g.: make-certs.sh /etc/weaksight/tls router.lan 10.0.0.10
set -euo pipefail
OUT=${1:-certs}
shift || true
DAYS=${DAYS:-825}
command -v openssl >/dev/null || { echo "make-certs.sh: openssl is not installed" >&2; exit 1; }
mkdir -p "$OUT"
cd "$OUT"
umask 077

san="DNS:localhost,IP:127.0.0.1"
for n in "$@"; do
  if [[ $n =~ ^[0-9.]+$ || $n == *:* ]]; then san="$san,IP:$n"; else san="$san,DNS:$n"; fi
done

openssl req -x509 -newkey rsa:2048 -nodes -days 3650 -subj "/CN=weaksight-ca" \
  -keyout ca.key -out ca.pem 2>/dev/null

issue() {  # issue NAME CN EXTENDED_KEY_USAGE SAN
  local name=$1 cn=$2 eku=$3 alt=$4
  openssl req -newkey rsa:2048 -nodes -subj "/CN=$cn" -keyout "$name.key" -out "$name.csr" 2>/dev/null
  printf "subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=%s\n" \
    "$alt" "$eku" > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$DAYS" \
    -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}
issue router weaksight-router serverAuth,clientAuth "$san"
issue client weaksight-client clientAuth "DNS:weaksight-client"
# one identity per service and role: the access control of deploy/multi-host/router-*.json5 matches the CN
IDENTITIES=${IDENTITIES:-bridge segmenter recognizer labeler trainer annotator operator viewer}
for id in $IDENTITIES; do
  [[ $id =~ ^[A-Za-z0-9_.-]+$ ]] || { echo "make-certs.sh: bad identity name '$id'" >&2; exit 1; }
  issue "$id" "$id" clientAuth "DNS:$id"
  chmod 644 "$id.pem"
done
rm -f ca.srl
chmod 644 ca.pem router.pem client.pem
echo "certificates in $(pwd): ca.pem router.pem router.key client.pem client.key (router names: $san)"
echo "identities (CN = name, <name>.pem/.key): $IDENTITIES"
