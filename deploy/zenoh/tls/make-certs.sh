#!/bin/sh
# Issue a site CA and one TLS identity per SAP-CoPE host for Zenoh mutual TLS
# (router-tls-acl.json5 on the router, client-tls-<role>.json5 on each client).
#
#   sh deploy/zenoh/tls/make-certs.sh OUTDIR [ROUTER_HOSTNAME_OR_IP ...]
#
# OUTDIR/ca/            ca.pem, ca-key.pem: the site CA. ca-key.pem never leaves this
#                       directory (keep it offline; it is needed again only to issue or renew).
# OUTDIR/<role>/        one directory per host: <role>.pem (certificate, CN = role),
#                       <role>-key.pem (that host's private key, mode 600), ca.pem, install.sh.
#                       Copy the directory to its host only and run `sudo sh install.sh` there.
#
# Roles: router (server certificate; subjectAltName = localhost, 127.0.0.1 and the names or
# addresses given on the command line, which clients verify against the host of their
# endpoint), then the client roles cl, isn1, isn2, bridge, sim, monitor (override with
# SAPCOPE_ROLES="cl isn1 isn2 isn3 bridge sim monitor"). The router's access control binds
# each client certificate's common name to that role's rights (cert_common_names), so only
# the holder of cl-key.pem may publish commands, only isn1-key.pem isn/isn1/**, and so on.
# Keys are P-256 EC in PKCS#8 (what rustls, Zenoh's TLS, reads). A host that runs two
# processes (router and central layer on one machine) installs both directories.
#
# install.sh puts the files into ${SAPCOPE_TLS_DIR:-/etc/sapcope/tls}: the directory
# root:${SAPCOPE_GROUP:-sapcope} 0750, certificates 0644, the key root:sapcope 0640 (the
# service user reads it through its group; nobody else can).
set -eu
out=${1:?usage: make-certs.sh OUTDIR [ROUTER_HOSTNAME_OR_IP ...]}
shift
roles=${SAPCOPE_ROLES:-cl isn1 isn2 bridge sim monitor}
days=${SAPCOPE_CERT_DAYS:-825}
sans="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  case $name in
    *[!0-9.]*) sans="$sans,DNS:$name" ;;
    *) sans="$sans,IP:$name" ;;
  esac
done
umask 077
mkdir -p "$out"
out=$(cd "$out" && pwd)
ca="$out/ca"
if [ -e "$ca/ca-key.pem" ]; then
  echo "make-certs.sh: $ca/ca-key.pem exists; refusing to replace the site CA (use a new OUTDIR)" >&2
  exit 2
fi
mkdir -p "$ca"
openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$ca/ca-key.pem" 2>/dev/null
openssl req -x509 -new -key "$ca/ca-key.pem" -sha256 -days "$days" -subj "/CN=sapcope-site-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out "$ca/ca.pem"
chmod 644 "$ca/ca.pem"
chmod 600 "$ca/ca-key.pem"

# issue ROLE EXTENSIONS: OUTDIR/ROLE/{ROLE.pem,ROLE-key.pem,ca.pem,install.sh}
issue() {
  role=$1
  dir="$out/$role"
  work="$ca/.work-$role"
  mkdir -p "$dir" "$work"
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$dir/$role-key.pem" 2>/dev/null
  openssl req -new -key "$dir/$role-key.pem" -subj "/CN=$role" -out "$work/req.csr"
  printf '%s\n' "$2" > "$work/ext.cnf"
  openssl x509 -req -in "$work/req.csr" -CA "$ca/ca.pem" -CAkey "$ca/ca-key.pem" -CAcreateserial \
    -CAserial "$work/ca.srl" -days "$days" -sha256 -extfile "$work/ext.cnf" -out "$dir/$role.pem" 2>/dev/null
  rm -rf "$work"
  cp "$ca/ca.pem" "$dir/ca.pem"
  cat > "$dir/install.sh" <<EOF
#!/bin/sh
# Install the SAP-CoPE TLS identity "$role" on this host (run as root from this directory).
set -eu
here=\$(cd "\$(dirname "\$0")" && pwd)
dest=\${SAPCOPE_TLS_DIR:-/etc/sapcope/tls}
owner=\${SAPCOPE_TLS_OWNER:-root}
group=\${SAPCOPE_GROUP:-sapcope}
install -d -m 0750 -o "\$owner" -g "\$group" "\$dest"
install -m 0644 -o "\$owner" -g "\$group" "\$here/ca.pem" "\$dest/ca.pem"
install -m 0644 -o "\$owner" -g "\$group" "\$here/$role.pem" "\$dest/$role.pem"
install -m 0640 -o "\$owner" -g "\$group" "\$here/$role-key.pem" "\$dest/$role-key.pem"
echo "installed $role.pem, $role-key.pem and ca.pem into \$dest"
EOF
  chmod 644 "$dir/$role.pem" "$dir/ca.pem"
  chmod 600 "$dir/$role-key.pem"
  chmod 755 "$dir/install.sh"
  chmod 700 "$dir"
}

issue router "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans"

for role in $roles; do
  case $role in
    ca|router|*[!A-Za-z0-9_.-]*|'') echo "make-certs.sh: bad role name '$role'" >&2; exit 2 ;;
  esac
  issue "$role" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:$role"
done
echo "site CA in $out/ca (keep ca-key.pem there); one directory per host: router $roles"
