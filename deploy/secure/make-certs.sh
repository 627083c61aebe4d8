#!/bin/sh
# Create a certificate authority and one certificate per handtrack host role.
#
#   deploy/secure/make-certs.sh OUT_DIR [NAME ...]
#
# NAME defaults to: router cam0 cam1 fusion recorder. Each NAME gets NAME.pem (certificate,
# common name = NAME, which the router's access control uses as the subject) and
# NAME-key.pem. The CA (ca.pem, ca-key.pem) is created on the first run and reused later,
# so `make-certs.sh OUT_DIR cam2` adds a camera to an existing rig.
#
# ROUTER_SAN: the subjectAltName of the router's certificate; every client verifies the
# router's name against it, so list every name or address clients connect to, e.g.
#   ROUTER_SAN="DNS:router.lab,IP:192.168.1.10" deploy/secure/make-certs.sh /etc/handtrack/certs
# (default: DNS:localhost,IP:127.0.0.1). DAYS: validity in days (default 825).
# Keys are EC P-256. Keep ca-key.pem off the rig (it signs new members).
set -eu

if [ $# -lt 1 ]; then
    echo "usage: $0 OUT_DIR [NAME ...]" >&2
    exit 2
fi
out=$1
shift
[ $# -gt 0 ] || set -- router cam0 cam1 fusion recorder
days=${DAYS:-825}
router_san=${ROUTER_SAN:-DNS:localhost,IP:127.0.0.1}
ca_cn=${CA_CN:-handtrack rig CA}

mkdir -p "$out"
umask 077

newkey() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

if [ ! -f "$out/ca.pem" ]; then
    newkey "$out/ca-key.pem"
    openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days "$days" -subj "/CN=$ca_cn" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$out/ca.pem"
    echo "created CA $out/ca.pem"
fi

for name in "$@"; do
    case $name in
        *[!A-Za-z0-9_.-]*|'') echo "$0: bad name '$name' (letters, digits, _ . - only)" >&2; exit 2 ;;
    esac
    if [ "$name" = router ]; then
        san=$router_san
    else
        san="DNS:$name"
    fi
    ext=$(mktemp)
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=$san" >"$ext"
    newkey "$out/$name-key.pem"
    openssl req -new -key "$out/$name-key.pem" -subj "/CN=$name" -out "$out/$name.csr"
    openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
        -CAcreateserial -sha256 -days "$days" -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
    rm -f "$ext" "$out/$name.csr"
    echo "created $out/$name.pem (CN=$name, $san)"
done
chmod 644 "$out"/*.pem
chmod 600 "$out"/*-key.pem
