#!/usr/bin/env bash
# The site's certificates for zenoh mutual TLS, with openssl. Run it on the admin machine
# (offline if you can), never on a robot: the site directory holds the CA key.
#
#   make-certs.sh ca     SITE_DIR                   the site CA, once per site
#   make-certs.sh cell   SITE_DIR CELL_ID HOST      one robot: CN=cell-<CELL_ID>
#   make-certs.sh client SITE_DIR NAME              a fleet machine or an observer: CN=NAME
#   make-certs.sh router SITE_DIR HOST              the site router (router topology): CN=router
#
# ca      writes SITE_DIR/ca.pem and SITE_DIR/ca-key.pem (0600). Keep ca-key.pem offline.
# cell    writes the robot's bundle SITE_DIR/cell-<CELL_ID>/ with exactly what the robot needs
#         and nothing else: ca.pem (the CA certificate), cell-<CELL_ID>.pem and
#         cell-<CELL_ID>-key.pem (0600). SAN: HOST, localhost, 127.0.0.1; serverAuth and
#         clientAuth (the cell listens as a peer, or connects to the site router).
# client  writes SITE_DIR/<NAME>/ with ca.pem, <NAME>.pem and <NAME>-key.pem (0600):
#         clientAuth only and no host names, so a client certificate can never stand in
#         for a cell (or a router) towards another machine.
# router  writes SITE_DIR/router/ with ca.pem, router.pem, router-key.pem (0600); SAN HOST.
#
# The common name is the identity the ACLs match (deploy/zenoh/cell-tls-acl.json5 and
# router-tls-acl.json5, `cert_common_names`): add each new cell and each fleet or
# observer NAME to the subject it belongs to there. Names starting with `cell-` are
# reserved for cells, `router` for the router. Certificates last DAYS days (default 825).
set -euo pipefail
umask 077

usage() {
  sed -n '5,8p' "$0" >&2
  exit 2
}

DAYS=${DAYS:-825}
NAME_RE='^[A-Za-z0-9][A-Za-z0-9_-]{0,62}$'

need_ca() {  # the CA files of SITE_DIR
  [[ -f "$SITE/ca.pem" && -f "$SITE/ca-key.pem" ]] || {
    echo "make-certs.sh: no site CA in $SITE (run: make-certs.sh ca $SITE)" >&2
    exit 1
  }
}

make_leaf() {  # make_leaf <bundle dir> <CN> <ext text>
  local dir=$1 cn=$2 ext=$3
  if [[ -e "$dir/$cn.pem" ]]; then
    echo "make-certs.sh: $dir/$cn.pem exists; remove $dir to reissue" >&2
    exit 1
  fi
  mkdir -p "$dir"
  TMP=$(mktemp -d)
  trap 'rm -rf "$TMP"' EXIT
  openssl ecparam -name prime256v1 -genkey -noout -out "$dir/$cn-key.pem"
  chmod 600 "$dir/$cn-key.pem"
  openssl req -new -key "$dir/$cn-key.pem" -subj "/CN=$cn" -out "$TMP/leaf.csr"
  printf '%s\n' "$ext" >"$TMP/leaf.ext"
  openssl x509 -req -in "$TMP/leaf.csr" -CA "$SITE/ca.pem" -CAkey "$SITE/ca-key.pem" \
    -CAcreateserial -CAserial "$SITE/ca.srl" -days "$DAYS" -sha256 \
    -extfile "$TMP/leaf.ext" -out "$dir/$cn.pem" 2>/dev/null
  cp "$SITE/ca.pem" "$dir/ca.pem"
  chmod 644 "$dir/$cn.pem" "$dir/ca.pem"
  echo "$dir: ca.pem $cn.pem $cn-key.pem"
}

cmd=${1:-}
[[ $# -ge 2 ]] || usage
SITE=$2
case "$cmd" in
  ca)
    [[ $# -eq 2 ]] || usage
    if [[ -e "$SITE/ca-key.pem" ]]; then
      echo "make-certs.sh: $SITE/ca-key.pem exists; not overwriting the site CA" >&2
      exit 1
    fi
    mkdir -p "$SITE"
    openssl ecparam -name prime256v1 -genkey -noout -out "$SITE/ca-key.pem"
    chmod 600 "$SITE/ca-key.pem"
    openssl req -x509 -new -key "$SITE/ca-key.pem" -sha256 -days "$((DAYS * 4))" \
      -subj "/CN=rebar-site-ca" \
      -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
      -addext "keyUsage=critical,keyCertSign,cRLSign" -out "$SITE/ca.pem"
    chmod 644 "$SITE/ca.pem"
    echo "$SITE: ca.pem ca-key.pem (keep ca-key.pem offline; it never goes on a robot)"
    ;;
  cell)
    [[ $# -eq 4 ]] || usage
    id=$3 host=$4
    [[ "$id" =~ $NAME_RE ]] || { echo "make-certs.sh: bad CELL_ID $id (letters, digits, _ -)" >&2; exit 2; }
    [[ "$host" =~ ^[A-Za-z0-9.-]+$ ]] || { echo "make-certs.sh: bad HOST $host" >&2; exit 2; }
    need_ca
    san="DNS:$host,DNS:localhost,IP:127.0.0.1"
    [[ "$host" != localhost ]] || san="DNS:localhost,IP:127.0.0.1"
    make_leaf "$SITE/cell-$id" "cell-$id" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
    ;;
  client)
    [[ $# -eq 3 ]] || usage
    name=$3
    [[ "$name" =~ $NAME_RE ]] || { echo "make-certs.sh: bad NAME $name (letters, digits, _ -)" >&2; exit 2; }
    [[ "$name" != cell-* && "$name" != router ]] || {
      echo "make-certs.sh: names cell-* and router are reserved" >&2
      exit 2
    }
    need_ca
    make_leaf "$SITE/$name" "$name" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
    ;;
  router)
    [[ $# -eq 3 ]] || usage
    host=$3
    [[ "$host" =~ ^[A-Za-z0-9.-]+$ ]] || { echo "make-certs.sh: bad HOST $host" >&2; exit 2; }
    need_ca
    make_leaf "$SITE/router" "router" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:$host,DNS:localhost,IP:127.0.0.1"
    ;;
  *)
    usage
    ;;
esac
