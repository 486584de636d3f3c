#!/bin/sh
# Issue a site CA and one TLS identity per SAP-CoPE host for Zenoh mutual TLS
# (router-tls-acl.json5 on the router, client-tls-<role>.json5 on each client).
#
#   sh deploy/zenoh/tls/make-certs.sh OUTDIR [ROUTER_HOSTNAME_OR_IP ...]
#   sh deploy/zenoh/tls/make-certs.sh --issue OUTDIR ROLE [ROLE ...]
#
# The first form creates the site CA and every host's identity; the second issues more
# client identities (a new ceiling node isn3, a renewal after deleting OUTDIR/ROLE) with
# the existing CA in OUTDIR/ca.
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
usage="usage: make-certs.sh OUTDIR [ROUTER_HOSTNAME_OR_IP ...] | make-certs.sh --issue OUTDIR ROLE [ROLE ...]"
mode=site
if [ "${1:-}" = "--issue" ]; then
  mode=issue
  shift
fi
out=${1:?$usage}
shift
days=${SAPCOPE_CERT_DAYS:-825}
if [ "$mode" = issue ]; then
  [ $# -gt 0 ] || { echo "$usage" >&2; exit 2; }
  roles=$*
else
  roles=${SAPCOPE_ROLES:-cl isn1 isn2 bridge sim monitor}
  sans="DNS:localhost,IP:127.0.0.1"
  for name in "$@"; do
    case $name in
      *[!0-9.]*) sans="$sans,DNS:$name" ;;
      *) sans="$sans,IP:$name" ;;
    esac
  done
fi
for role in $roles; do
  case $role in
    ca|router|*[!A-Za-z0-9_.-]*) echo "make-certs.sh: bad role name '$role'" >&2; exit 2 ;;
  esac
done
umask 077
mkdir -p "$out"
out=$(cd "$out" && pwd)
ca="$out/ca"
if [ "$mode" = issue ]; then
  if [ ! -e "$ca/ca-key.pem" ]; then
    echo "make-certs.sh: no CA in $ca (create the site first: make-certs.sh OUTDIR ...)" >&2
    exit 2
  fi
  for role in $roles; do
    if [ -e "$out/$role" ]; then
      echo "make-certs.sh: $out/$role exists; remove it first to re-issue $role" >&2
      exit 2
    fi
  done
else
  if [ -e "$ca/ca-key.pem" ]; then
    echo "make-certs.sh: $ca/ca-key.pem exists; refusing to replace the site CA (add hosts with --issue)" >&2
    exit 2
  fi
  mkdir -p "$ca"
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$ca/ca-key.pem" 2>/dev/null
  openssl req -x509 -new -key "$ca/ca-key.pem" -sha256 -days "$days" -subj "/CN=sapcope-site-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$ca/ca.pem"
  chmod 644 "$ca/ca.pem"
  chmod 600 "$ca/ca-key.pem"
fi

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

if [ "$mode" = site ]; then
  issue router "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans"
fi

for role in $roles; do
  issue "$role" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:$role"
done
if [ "$mode" = site ]; then
  echo "site CA in $out/ca (keep ca-key.pem there); one directory per host: router $roles"
else
  echo "issued with the CA in $out/ca: $roles (each needs a subject and policy in the router's ACL)"
fi
