#!/bin/sh
# Make a test CA and certificates it signed for zenoh mTLS: one for the router, one per role.
#
#   deploy/make-test-certs.sh OUT_DIR [SAN ...]
#
# OUT_DIR gets ca.pem and ca-key.pem, router.pem and router-key.pem, and <role>.pem and
# <role>-key.pem for each of learner, actor, evaluator and api (the certificate's CN is the role,
# which access_control can match with `cert_common_names`). The router's subjectAltName always
# names DNS:router (the compose network), DNS:localhost and IP:127.0.0.1; add the names or addresses
# actor machines dial as extra arguments, e.g. DNS:head.example.org IP:10.0.0.2.
#
# For tests and trials: the keys are unencrypted and the certificates last 30 days
# (ZENRL_CERT_DAYS overrides). Never commit OUT_DIR (deploy/secrets/ is git-ignored), and keep
# ca-key.pem off the actor machines.
set -eu

if [ $# -lt 1 ]; then
    echo "usage: $0 OUT_DIR [SAN ...]   (e.g. $0 deploy/secrets/tls DNS:head.example.org)" >&2
    exit 2
fi
command -v openssl >/dev/null || { echo "$0: openssl is not installed" >&2; exit 1; }

out=$1
shift
days=${ZENRL_CERT_DAYS:-30}
san="DNS:router,DNS:localhost,IP:127.0.0.1"
for extra in "$@"; do
    san="$san,$extra"
done

mkdir -p "$out"
umask 077  # keys readable by their owner only
cd "$out"

openssl req -x509 -newkey rsa:2048 -nodes -days "$days" -subj /CN=zenrl-test-ca \
    -keyout ca-key.pem -out ca.pem 2>/dev/null

sign() {  # sign NAME EXTENSIONS: NAME-key.pem and NAME.pem, signed by the CA
    openssl req -newkey rsa:2048 -nodes -subj "/CN=$1" -keyout "$1-key.pem" -out "$1.csr" \
        2>/dev/null
    printf '%s\n' "$2" > "$1.ext"
    # -extfile makes an X.509 v3 certificate, which zenoh's TLS stack requires.
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days "$days" \
        -extfile "$1.ext" -out "$1.pem" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
}

sign router "subjectAltName=$san
extendedKeyUsage=serverAuth"
for role in learner actor evaluator api; do
    sign "$role" "subjectAltName=DNS:$role
extendedKeyUsage=clientAuth"
done
rm -f ca.srl
chmod 644 ca.pem router.pem learner.pem actor.pem evaluator.pem api.pem

echo "wrote $(pwd): ca.pem, router.pem, learner.pem, actor.pem, evaluator.pem, api.pem and their keys"
