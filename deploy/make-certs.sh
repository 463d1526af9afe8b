#!/bin/sh
# Make everything the secured deployment (deploy/zenoh/*-secure.json5,
# docs/DEPLOYMENT.md) needs, one directory per place, in the current
# directory. Needs sh and the openssl command.
#
#   deploy/make-certs.sh 192.168.1.20            # the slave site's IP address
#   deploy/make-certs.sh slave.lab.example.org   # or its DNS name
#
# It writes:
#
#   issuer/       ca.key, ca.crt: the private certificate authority. Keep it
#                 on the machine that issues certificates, on neither site.
#   slave-site/   copy to the slave site (teleop-server), run from inside it:
#                   slave-site-secure.json5  with this site's own password
#                   slave-server-via-router.json5  the server's, when a slave-site
#                                            router runs slave-site-secure.json5
#                   certs/ca.crt             the CA (checks the master's certificate)
#                   certs/slave-site.crt     its TLS certificate (subjectAltName = the
#                   certs/slave-site.key     address above) and private key
#                   certs/dictionary.txt     user:password of every user it admits
#   master-site/  copy to the master site (teleop-client), run from inside it:
#                   master-site-secure.json5 with this site's own password
#                   certs/ca.crt             the CA (checks the slave's certificate)
#                   certs/master-site.crt    its TLS client certificate (CN master-site,
#                   certs/master-site.key    for mutual TLS) and private key
#
# Each site gets its own random password (openssl rand); the master site
# gets only its own user, password, certificate and the CA certificate:
# never the slave's password, the dictionary or the CA's key. The slave
# site's dictionary holds the master site's password (to check it) and the
# slave site's own (for a slave-site router, docs/DEPLOYMENT.md).
#
# It refuses to overwrite an existing issuer/, slave-site/ or master-site/:
# a second run would make a new CA that neither deployed site trusts.
set -eu
name="${1:?usage: make-certs.sh <address or DNS name of the slave site>}"
days="${DAYS:-825}"
here="$(cd "$(dirname "$0")" && pwd)"
templates="$here/zenoh"
for d in issuer slave-site master-site; do
  if [ -e "$d" ]; then
    echo "make-certs.sh: $PWD/$d exists; move it away first (a new CA would not be trusted by the deployed sites)" >&2
    exit 2
  fi
done
for t in slave-site-secure.json5 slave-server-via-router.json5 master-site-secure.json5; do
  [ -f "$templates/$t" ] || { echo "make-certs.sh: template $templates/$t not found" >&2; exit 2; }
done
case "$name" in
  *[!0-9.]*) san="DNS:$name" ;;
  *) san="IP:$name" ;;
esac

umask 077
mkdir -p issuer slave-site/certs master-site/certs

# The certificate authority.
openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days "$days" \
  -subj "/CN=teleop CA" -keyout issuer/ca.key -out issuer/ca.crt 2>/dev/null

# issue <dir> <cn> <extensions>: a key and a certificate signed by the CA.
issue() {
  openssl req -newkey rsa:2048 -nodes -sha256 -subj "/CN=$2" \
    -keyout "$1/$2.key" -out "$1/$2.csr" 2>/dev/null
  printf '%s\n' "$3" > "$1/$2.ext"
  openssl x509 -req -in "$1/$2.csr" -CA issuer/ca.crt -CAkey issuer/ca.key \
    -CAcreateserial -days "$days" -sha256 -extfile "$1/$2.ext" \
    -out "$1/$2.crt" 2>/dev/null
  rm -f "$1/$2.csr" "$1/$2.ext"
}
# The slave site's certificate: the name the master connects to (the
# subjectAltName), common name slave-site; also a client certificate, for a
# server that connects to a slave-site router.
issue slave-site/certs slave-site "subjectAltName=$san
basicConstraints=CA:FALSE
keyUsage=digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth"
# The master site's client certificate (mutual TLS): the slave's ACL
# requires its common name, master-site, beside the user name.
issue master-site/certs master-site "basicConstraints=CA:FALSE
keyUsage=digitalSignature,keyEncipherment
extendedKeyUsage=clientAuth"
rm -f issuer/ca.srl
cp issuer/ca.crt slave-site/certs/ca.crt
cp issuer/ca.crt master-site/certs/ca.crt

# One random password per site (hex: nothing json5 or the dictionary's
# user:password lines would read differently).
slave_pw="$(openssl rand -hex 24)"
master_pw="$(openssl rand -hex 24)"
printf 'master-site:%s\nslave-site:%s\n' "$master_pw" "$slave_pw" > slave-site/certs/dictionary.txt
# written <template> <site> <password>: <site>/<template> from
# deploy/zenoh/<template>, with the site's own password.
written() {
  {
    printf '// Written by deploy/make-certs.sh for %s from deploy/zenoh/%s,\n' "$name" "$1"
    printf '// with this site'"'"'s own password: keep this file on the %s site only.\n' "${2%-site}"
    sed "s/change-me-$2/$3/" "$templates/$1"
  } > "$2/$1"
}
written slave-site-secure.json5 slave-site "$slave_pw"
written slave-server-via-router.json5 slave-site "$slave_pw"
written master-site-secure.json5 master-site "$master_pw"
if grep -q change-me slave-site/*.json5 master-site/*.json5; then
  echo "make-certs.sh: a change-me password is left in a generated config" >&2
  exit 1
fi
chmod 600 issuer/ca.key slave-site/certs/*.key master-site/certs/*.key \
  slave-site/certs/dictionary.txt slave-site/*.json5 master-site/*.json5
chmod 644 issuer/ca.crt slave-site/certs/*.crt master-site/certs/*.crt

echo "issuer/       ca.key ca.crt (keep off both sites)"
echo "slave-site/   slave-site-secure.json5 slave-server-via-router.json5 certs/{ca.crt,slave-site.crt,slave-site.key,dictionary.txt} (subjectAltName $san)"
echo "master-site/  master-site-secure.json5 certs/{ca.crt,master-site.crt,master-site.key}"
