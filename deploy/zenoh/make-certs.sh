#!/usr/bin/env bash
# Make a local certificate authority, a router certificate and one client certificate per
# promptservo service, for Zenoh TLS / mutual TLS (deploy/zenoh/router-*.json5), plus random
# passwords for user/password authentication. See deploy/zenoh/README.md.
set -euo pipefail

DEFAULT_SERVICES="gateway servo sim segmenter composer monitor"
OUT="deploy/zenoh/certs"
DAYS=825
FORCE=0
HOSTS=()
SERVICES=()

usage() {
  cat <<EOF
Usage: $(basename "$0") [--out DIR] [--days N] [--host NAME]... [--force] [SERVICE...]

Makes, in DIR (default: $OUT, git-ignored):
  ca.pem, ca.key              a local certificate authority (EC P-256, $DAYS days)
  router.pem, router.key      the router's certificate; subject alternative names
                              localhost, 127.0.0.1, router (+ every --host NAME)
  <service>.pem, .key         one client certificate per service, CN = the service name;
                              Zenoh's access control matches that CN (cert_common_names)
  usrpwd.txt                  the router's user:password dictionary (random passwords)
  client-<service>-usrpwd.json5
                              that service's client config for router-usrpwd.json5

SERVICE... defaults to: $DEFAULT_SERVICES

Idempotent: files that exist are kept, missing ones are made (so adding a service later only
adds its files, signed by the same CA). --force remakes everything, CA included; every
certificate and password issued before stops working.

  --out DIR     where to write (made if missing)
  --days N      validity of new certificates in days (default $DAYS)
  --host NAME   another DNS name or IP address the router is reached by (repeatable), e.g.
                --host zenoh.example.org --host 10.0.0.5 for a remote GPU segmenter
  --force       remake everything
  -h, --help    this help

Paths inside the generated json5 files are DIR as given, so run the services from the same
working directory (the repository root, for the default DIR).
EOF
}

die() { echo "make-certs.sh: $*" >&2; exit 2; }

while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --out) [ $# -ge 2 ] || die "--out needs a folder"; OUT="$2"; shift 2 ;;
    --out=*) OUT="${1#--out=}"; shift ;;
    --days) [ $# -ge 2 ] || die "--days needs a number"; DAYS="$2"; shift 2 ;;
    --days=*) DAYS="${1#--days=}"; shift ;;
    --host) [ $# -ge 2 ] || die "--host needs a name or address"; HOSTS+=("$2"); shift 2 ;;
    --host=*) HOSTS+=("${1#--host=}"); shift ;;
    --force) FORCE=1; shift ;;
    -*) die "unknown option $1 (see --help)" ;;
    *) SERVICES+=("$1"); shift ;;
  esac
done

command -v openssl >/dev/null 2>&1 || die "openssl is not installed (apt-get install openssl)"
[[ "$DAYS" =~ ^[1-9][0-9]*$ ]] || die "--days must be a positive whole number, got '$DAYS'"
[ ${#SERVICES[@]} -gt 0 ] || read -r -a SERVICES <<<"$DEFAULT_SERVICES"
for s in "${SERVICES[@]}"; do
  # The name becomes a certificate CN, a Zenoh username and a file name: keep it plain.
  [[ "$s" =~ ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$ ]] \
    || die "service name '$s' must be 1-64 letters, digits, '_', '-', '.'"
  [ "$s" != "router" ] && [ "$s" != "ca" ] || die "'$s' is reserved (router and CA files)"
done

mkdir -p "$OUT"
umask 077
OUT="${OUT%/}"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

if [ "$FORCE" = 1 ]; then
  rm -f "$OUT"/ca.pem "$OUT"/ca.key "$OUT"/ca.srl "$OUT"/router.pem "$OUT"/router.key \
    "$OUT"/usrpwd.txt "$OUT"/client-*-usrpwd.json5
  for s in "${SERVICES[@]}"; do rm -f "$OUT/$s.pem" "$OUT/$s.key"; done
fi

made=()

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# --- the certificate authority
if [ ! -s "$OUT/ca.pem" ] || [ ! -s "$OUT/ca.key" ]; then
  [ ! -e "$OUT/router.pem" ] || die "$OUT/ca.pem or ca.key is missing but certificates signed" \
    "by it remain; use --force to remake everything"
  newkey "$OUT/ca.key"
  openssl req -x509 -new -key "$OUT/ca.key" -sha256 -days "$DAYS" \
    -subj "/O=promptservo/CN=promptservo local CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$OUT/ca.pem" 2>/dev/null
  made+=("ca.pem")
fi

# sign NAME CN EXTFILE: a key and a certificate for CN, signed by the CA.
sign() {
  local name="$1" cn="$2" ext="$3"
  newkey "$OUT/$name.key"
  openssl req -new -key "$OUT/$name.key" -subj "/O=promptservo/CN=$cn" \
    -out "$TMP/$name.csr" 2>/dev/null
  openssl x509 -req -in "$TMP/$name.csr" -CA "$OUT/ca.pem" -CAkey "$OUT/ca.key" \
    -CAcreateserial -CAserial "$OUT/ca.srl" -days "$DAYS" -sha256 -extfile "$ext" \
    -out "$OUT/$name.pem" 2>/dev/null
  openssl verify -CAfile "$OUT/ca.pem" "$OUT/$name.pem" >/dev/null \
    || die "the new certificate $OUT/$name.pem does not verify against $OUT/ca.pem"
  made+=("$name.pem")
}

# --- the router: a server certificate (and a client one, to mesh with other routers)
if [ ! -s "$OUT/router.pem" ] || [ ! -s "$OUT/router.key" ]; then
  san="DNS:localhost,IP:127.0.0.1,DNS:router"
  for h in "${HOSTS[@]+"${HOSTS[@]}"}"; do
    if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then san+=",IP:$h"; else san+=",DNS:$h"; fi
  done
  cat >"$TMP/router.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
EOF
  sign router router "$TMP/router.ext"
elif [ ${#HOSTS[@]} -gt 0 ]; then
  echo "make-certs.sh: $OUT/router.pem exists; delete it (or use --force) to add --host names" >&2
fi

# --- one client certificate per service: CN = the service name
cat >"$TMP/client.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
EOF
for s in "${SERVICES[@]}"; do
  if [ ! -s "$OUT/$s.pem" ] || [ ! -s "$OUT/$s.key" ]; then
    sign "$s" "$s" "$TMP/client.ext"
  fi
done

# --- user/password: a random password per service, and its client config
touch "$OUT/usrpwd.txt"
for s in "${SERVICES[@]}"; do
  if ! grep -q "^$s:" "$OUT/usrpwd.txt"; then
    pw="$(openssl rand -hex 24)"
    echo "$s:$pw" >>"$OUT/usrpwd.txt"
    made+=("usrpwd.txt:$s")
  fi
  pw="$(grep "^$s:" "$OUT/usrpwd.txt" | head -n 1 | cut -d: -f2-)"
  cfg="$OUT/client-$s-usrpwd.json5"
  if [ ! -s "$cfg" ] || ! grep -q "\"$pw\"" "$cfg"; then
    cat >"$cfg" <<EOF
// Generated by deploy/zenoh/make-certs.sh: the client config of "$s" for router-usrpwd.json5
// (user/password over TLS). It holds a secret: keep it out of version control.
{
  mode: "client",
  connect: { endpoints: ["tls/localhost:7447"] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  transport: {
    link: {
      protocols: ["tls"],
      tls: { root_ca_certificate: "$OUT/ca.pem", verify_name_on_connect: true },
    },
    auth: { usrpwd: { user: "$s", password: "$pw" } },
  },
}
EOF
    made+=("client-$s-usrpwd.json5")
  fi
done

chmod 600 "$OUT"/*.key "$OUT/usrpwd.txt" "$OUT"/client-*-usrpwd.json5
chmod 644 "$OUT"/*.pem
if [ ${#made[@]} -eq 0 ]; then
  echo "make-certs.sh: everything in $OUT already exists (use --force to remake)"
else
  echo "make-certs.sh: made in $OUT: ${made[*]}"
fi
