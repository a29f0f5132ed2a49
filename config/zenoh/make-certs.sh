#!/usr/bin/env bash
# Make the farm's certificate authority and the certificates of the bus's parties, for
# zenoh's mutual TLS (see README.md in this folder).
#
#   make-certs.sh OUTDIR [CN ...]      (default CNs: router ws0 ws1 conveyor-ws0 conveyor-ws1 farmer)
#
# The CA (OUTDIR/ca.key, ca.pem) is made on the first run and reused after, so a new
# party is added later with `make-certs.sh OUTDIR ws1`. Each CN gets CN.key (EC P-256,
# PKCS#8) and CN.pem signed by the CA, usable as TLS server and client. Subject
# alternative names: $SAN when set (e.g. SAN="DNS:router.farm.local,IP:10.0.0.2"), else
# DNS:router.farm.local for "router" and DNS:<CN> for the others; a client checks the
# name it connects to against the SAN of the listener's certificate (the router's, or a
# peer-mode daemon's). Certificates last $DAYS days (default 825), the CA 3650.
set -euo pipefail
out=${1:?usage: make-certs.sh OUTDIR [CN ...]}
shift
if [ $# -gt 0 ]; then names=("$@"); else names=(router ws0 ws1 conveyor-ws0 conveyor-ws1 farmer); fi
days=${DAYS:-825}
mkdir -p "$out"
cd "$out"
umask 077  # keys readable by their owner only; install them with the modes you need

if [ ! -f ca.key ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 3650 \
    -subj "/CN=cvf farm CA" -keyout ca.key -out ca.pem \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign"
fi

for cn in "${names[@]}"; do
  if [ -n "${SAN:-}" ]; then san=$SAN
  elif [ "$cn" = router ]; then san="DNS:router.farm.local"
  else san="DNS:$cn"; fi
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -subj "/CN=$cn" -keyout "$cn.key" -out "$cn.csr"
  printf '%s\n' "basicConstraints=CA:FALSE" "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$san" > "$cn.ext"
  openssl x509 -req -in "$cn.csr" -CA ca.pem -CAkey ca.key -CAcreateserial \
    -days "$days" -extfile "$cn.ext" -out "$cn.pem"
  rm -f "$cn.csr" "$cn.ext"
  echo "made $out/$cn.pem (CN=$cn, $san)" >&2
done
