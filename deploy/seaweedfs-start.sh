#!/bin/sh
# SeaweedFS for the scale-out compose profile: S3 on :8333 that answers signed requests only, for
# the one identity in NMP_S3_ACCESS_KEY / NMP_S3_SECRET_KEY, with the bucket NMP_S3_BUCKET made
# at startup if it is missing (the server never creates buckets). Data in /data (volume nmp-s3).
set -eu
: "${NMP_S3_BUCKET:?}" "${NMP_S3_ACCESS_KEY:?}" "${NMP_S3_SECRET_KEY:?}"
umask 077
cat > /tmp/s3.json <<JSON
{"identities": [{"name": "nmp", "credentials": [{"accessKey": "${NMP_S3_ACCESS_KEY}", "secretKey": "${NMP_S3_SECRET_KEY}"}],
  "actions": ["Admin", "Read", "Write", "List", "Tagging"]}]}
JSON
exec weed mini \
  -dir=/data \
  -ip.bind=0.0.0.0 \
  -s3.config=/tmp/s3.json \
  -bucket="${NMP_S3_BUCKET}" \
  -s3.autoCreateBucket=false \
  -webdav=false \
  -admin.ui=false \
  -master.telemetry=false
