#!/bin/sh
# Make a private certificate authority, a certificate for the slave site
# (teleop-server, the TLS listener) and the user/password dictionary, in
# ./certs, for deploy/zenoh/*-secure.json5. Needs the openssl command.
#
#   deploy/make-certs.sh 192.168.1.20            # the slave site's IP address
#   deploy/make-certs.sh slave.lab.example.org   # or its DNS name
#
# Copy certs/ca.crt and certs/credentials.txt to the master site as well;
# certs/ca.key stays with whoever issues certificates, certs/slave-site.key
# on the slave site only. Replace the passwords in credentials.txt and in
# both json5 files before real use.
set -eu
name="${1:?usage: make-certs.sh <address or DNS name of the slave site>}"
days="${DAYS:-825}"
mkdir -p certs
cd certs
case "$name" in
  *[!0-9.]*) san="DNS:$name" ;;
  *) san="IP:$name" ;;
esac
openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days "$days" \
  -subj "/CN=teleop test CA" -keyout ca.key -out ca.crt 2>/dev/null
openssl req -newkey rsa:2048 -nodes -sha256 \
  -subj "/CN=$name" -keyout slave-site.key -out slave-site.csr 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' "$san" > slave-site.ext
openssl x509 -req -in slave-site.csr -CA ca.crt -CAkey ca.key -CAcreateserial \
  -days "$days" -sha256 -extfile slave-site.ext -out slave-site.crt 2>/dev/null
rm -f slave-site.csr slave-site.ext ca.srl
printf 'slave-site:change-me-slave-site\nmaster-site:change-me-master-site\n' > credentials.txt
chmod 600 ca.key slave-site.key credentials.txt
echo "certs/: ca.crt ca.key slave-site.crt slave-site.key credentials.txt (subjectAltName $san)"
