#!/bin/sh
# Run once before the replicas (compose service auth-init): make the token key pair if there is none.
#   /signing  (volume nmp-signing): signing-key.pem, the private key; the operator and the simulated fleet sign with it
#   /auth     (volume nmp-auth):    signing-key.pub.pem, which every replica verifies with, and revoked.json
# Idempotent: an existing key is kept (replacing it would void every token it signed).
set -eu
if [ ! -f /signing/signing-key.pem ]; then
  nmp-server keygen --out /signing
fi
# Only the public half goes where the replicas can read it; copied each run, so a key rotated in
# /signing (keygen --force) reaches them at their next start.
cp /signing/signing-key.pub.pem /auth/signing-key.pub.pem.tmp
mv /auth/signing-key.pub.pem.tmp /auth/signing-key.pub.pem
echo "auth-init: replicas verify tokens with /auth/signing-key.pub.pem"
