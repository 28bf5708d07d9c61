#!/usr/bin/env bash
# Make a private CA and certificates for a SkillMemo fleet (mutual TLS between memd and robots).
#   bash docker/make-certs.sh OUT_DIR [MEMD_HOST ...]
# writes OUT_DIR/{ca,memd,robot}.pem and *-key.pem; MEMD_HOST names go into memd's certificate
# (default: memd localhost 127.0.0.1).  Keep the keys out of git.
set -euo pipefail
out="${1:?usage: make-certs.sh OUT_DIR [MEMD_HOST ...]}"; shift || true
hosts=("$@"); [ $# -gt 0 ] || hosts=(memd localhost 127.0.0.1)
mkdir -p "$out"
cd "$out"
san=""
for h in "${hosts[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
san="${san%,}"
openssl req -x509 -newkey rsa:2048 -nodes -days 825 -subj "/CN=skillmemo-fleet-ca" \
  -keyout ca-key.pem -out ca.pem 2>/dev/null
make_cert() {  # name cn extfile-content
  openssl req -newkey rsa:2048 -nodes -subj "/CN=$2" -keyout "$1-key.pem" -out "$1.csr" 2>/dev/null
  printf '%s\n' "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 825 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
make_cert memd memd "subjectAltName=$san
extendedKeyUsage=serverAuth"
make_cert robot robot "subjectAltName=DNS:robot
extendedKeyUsage=clientAuth"
chmod 600 ./*-key.pem
echo "certificates in $out: ca.pem memd.pem memd-key.pem robot.pem robot-key.pem (memd SAN: $san)"
