#!/usr/bin/env bash
# Make the site's certificates for zenoh mutual TLS with openssl.
#
#   deploy/tls/make-certs.sh OUT_DIR [CELL_HOST]
#
# Writes into OUT_DIR:
#   ca.pem / ca-key.pem                 the site CA (keep ca-key.pem offline)
#   cell.pem / cell-key.pem             the cell service (CN=cell; SAN CELL_HOST, localhost,
#                                       127.0.0.1): its listen and connect identity
#   fleet-manager.pem / -key.pem        a fleet identity: may submit jobs and release e-stops
#   observer.pem / observer-key.pem     a site client signed by the CA but not in the fleet:
#                                       may watch state/events and engage the e-stop only
#   rogue-ca.pem, rogue.pem / rogue-key.pem   signed by another CA (tests: must be refused)
#
# The common names are what deploy/zenoh/cell-tls-acl.json5 matches in its ACL subjects;
# add one `make_leaf <name>` per fleet machine and list its CN in the `fleet` subject.
set -euo pipefail
OUT=${1:?usage: make-certs.sh OUT_DIR [CELL_HOST]}
HOST=${2:-cell.local}
DAYS=${DAYS:-825}
mkdir -p "$OUT"
cd "$OUT"

make_ca() {  # make_ca <prefix> <CN>
  openssl ecparam -name prime256v1 -genkey -noout -out "$1-key.pem"
  openssl req -x509 -new -key "$1-key.pem" -sha256 -days "$DAYS" -subj "/CN=$2" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$1.pem"
}

make_leaf() {  # make_leaf <name> [ca-prefix]
  local name=$1 ca=${2:-ca}
  openssl ecparam -name prime256v1 -genkey -noout -out "$name-key.pem"
  openssl req -new -key "$name-key.pem" -subj "/CN=$name" -out "$name.csr"
  cat > "$name.ext" <<EXT
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:$HOST,DNS:localhost,IP:127.0.0.1,DNS:$name
EXT
  openssl x509 -req -in "$name.csr" -CA "$ca.pem" -CAkey "$ca-key.pem" -CAcreateserial \
    -days "$DAYS" -sha256 -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}

make_ca ca rebar-site-ca
make_leaf cell
make_leaf fleet-manager
make_leaf observer
make_ca rogue-ca rogue-ca
make_leaf rogue rogue-ca
chmod 600 ./*-key.pem
echo "certificates written to $OUT"
