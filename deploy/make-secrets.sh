#!/usr/bin/env bash
# The secrets of a skillbus deployment with roles and TLS: for deploy/compose.secure.yaml,
# deploy/k8s/ and hosts that join it (docs/deploy.md, docs/security.md).
#
#   deploy/make-secrets.sh [DIR]          # default deploy/secrets (kept out of git and images)
#
# Writes into DIR, readable by you only, and refuses to overwrite an existing set:
#   credentials.txt          the router's "user:password" line per identity (learner, worker,
#                            recorder, cli, robot, checker), random passwords: router-acl.json5 reads
#                            it as deploy/zenoh/credentials.txt
#   client-<identity>.json5  that identity's Zenoh client config: its user and password
#                            (the roles of router-acl.json5) and the CA to check the router's
#                            certificate, deploy/secrets/certs/ca-cert.pem, a path relative to
#                            the working directory: the checkout's root on a host, /skillbus
#                            in the containers, where compose and k8s mount it
#   certs/                   ca-cert.pem, ca-key.pem, router-cert.pem, router-key.pem
#                            (deploy/zenoh/make-certs.sh). The router's certificate is valid
#                            for "router" (compose), skillbus-router and its cluster names
#                            (k8s, namespace skillbus), localhost, 127.0.0.1 and the names in
#                            $ROUTER_NAMES (space-separated: the host name other machines use).
#                            ca-key.pem signs more certificates; no service needs it.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
dir=${1:-$here/secrets}
if [ -e "$dir/credentials.txt" ]; then
  echo "make-secrets.sh: $dir already holds secrets; remove it first to make new ones" >&2
  exit 1
fi
umask 077
mkdir -p "$dir"
: > "$dir/credentials.txt"
for identity in learner worker recorder cli robot checker; do
  password=$(openssl rand -hex 24)
  echo "$identity:$password" >> "$dir/credentials.txt"
  # The shipped example with this identity's password, and the TLS section of client-tls.json5.
  {
    echo "// The \"$identity\" identity of a router with roles and TLS (deploy/make-secrets.sh):"
    echo "//   skillbus ... --config deploy/secrets/client-$identity.json5 --connect tls/ROUTER:7447"
    sed -e '/^\/\//d' -e "s/change-me-$identity/$password/" \
        -e 's|^  transport: {$|  transport: {\n    link: { tls: { root_ca_certificate: "deploy/secrets/certs/ca-cert.pem" } },|' \
        "$here/zenoh/client-$identity.json5"
  } > "$dir/client-$identity.json5"
  grep -q "$password" "$dir/client-$identity.json5" || { echo "make-secrets.sh: no password line in client-$identity.json5" >&2; exit 1; }
done
CERT_DIR="$dir/certs" \
EXTRA_DNS="skillbus-router skillbus-router.skillbus skillbus-router.skillbus.svc skillbus-router.skillbus.svc.cluster.local ${ROUTER_NAMES:-}" \
  "$here/zenoh/make-certs.sh" router 127.0.0.1 > /dev/null
rm -f "$dir/certs/ca-cert.srl"
echo "make-secrets.sh: wrote $dir (credentials.txt, client-{learner,worker,recorder,cli,robot,checker}.json5, certs/)"
