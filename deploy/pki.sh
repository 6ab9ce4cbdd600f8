#!/usr/bin/env bash
# deploy/pki.sh: a site's certificate authority, the router's, edges' and operators'
# certificates, and the mutual-TLS Zenoh configs (with the router's access control) that match
# them. Run `deploy/pki.sh --help`; docs/security-transport.md explains the whole setup.
set -euo pipefail
umask 077

usage() {
    cat <<'EOF'
Usage: deploy/pki.sh --site SITE --out DIR [--edge MACHINE]... [--operator NAME]... [options]

Creates (or, with --add, extends) a site's public-key infrastructure for Zenoh mutual TLS, and
writes the site's Zenoh configs for it:

  DIR/ca/ca.crt, ca.key                 the site CA (ECDSA P-256; the key never leaves this host)
  DIR/router/router.crt, router.key     the router (CN router.SITE; SANs: IP 127.0.0.1,
                                        DNS localhost, and every --router-name / --router-ip)
  DIR/edges/MACHINE.crt, MACHINE.key    one per --edge      (CN edge.SITE.MACHINE)
  DIR/operators/NAME.crt, NAME.key      one per --operator  (CN operator.SITE.NAME)
  DIR/zenoh/router.json5                the router: mTLS listener, access control for every
                                        edge and operator certificate present in DIR
  DIR/zenoh/edge-MACHINE.json5          an edge's client config
  DIR/zenoh/operator-NAME.json5         an operator station's client config

Certificate common names say the role and the identity: edge.SITE.MACHINE and
operator.SITE.NAME (SITE, MACHINE and NAME are loggrip key chunks, [A-Za-z0-9_-]{1,64}, so the
dots separate them unambiguously). The router's access control grants by these names:
an edge may publish, declare its command queryable, answer commands and hold its liveliness
token only under loggrip/SITE/MACHINE/; only operators may send commands and heartbeats;
anyone else, including a client with no certificate, gets nothing.

Keys are PKCS#8 PEM, mode 0600 (the script runs with umask 077). Copy to each machine only
what it needs: ca/ca.crt, its own .crt and .key, and its .json5.

Options:
  --site SITE          the site (required)
  --out DIR            where to write (required)
  --edge MACHINE       issue an edge certificate (repeatable)
  --operator NAME      issue an operator certificate (repeatable)
  --days N             validity of the router, edge and operator certificates (default 397)
  --ca-days N          validity of the CA certificate (default 3650)
  --router-name HOST   another DNS name in the router certificate (repeatable)
  --router-ip IP       another IP address in the router certificate (repeatable)
  --listen ENDPOINT    where the router listens (default tls/127.0.0.1:7447)
  --connect ENDPOINT   where edges and operators connect (default: the --listen endpoint);
                       its host must be one of the router certificate's names or addresses
  --paths-prefix DIR   the directory the configs name for the files (default: DIR, made
                       absolute); use it when the files will live elsewhere on the machines,
                       e.g. --paths-prefix /etc/loggrip/pki
  --add                use the existing CA in DIR: issue the certificates that do not exist yet
                       and rewrite the configs for every certificate present
  --force              replace an existing CA (every certificate it signed stops working)
  -h, --help           this text

Example (the configs in deploy/zenoh/tls/ were written like this):
  deploy/pki.sh --site site-a --out /tmp/pki --edge forwarder-1 --edge forwarder-2 \
      --operator station-1 --paths-prefix /etc/loggrip/pki
EOF
}

die() {
    echo "pki.sh: $*" >&2
    exit 1
}

site=""
out=""
edges=()
operators=()
days=397
ca_days=3650
router_names=()
router_ips=()
listen="tls/127.0.0.1:7447"
connect=""
prefix=""
add=0
force=0

need_value() {
    [[ $# -ge 2 && -n "$2" ]] || die "$1 needs a value (see --help)"
}

while [[ $# -gt 0 ]]; do
    case "$1" in
        --site) need_value "$@"; site="$2"; shift 2 ;;
        --out) need_value "$@"; out="$2"; shift 2 ;;
        --edge) need_value "$@"; edges+=("$2"); shift 2 ;;
        --operator) need_value "$@"; operators+=("$2"); shift 2 ;;
        --days) need_value "$@"; days="$2"; shift 2 ;;
        --ca-days) need_value "$@"; ca_days="$2"; shift 2 ;;
        --router-name) need_value "$@"; router_names+=("$2"); shift 2 ;;
        --router-ip) need_value "$@"; router_ips+=("$2"); shift 2 ;;
        --listen) need_value "$@"; listen="$2"; shift 2 ;;
        --connect) need_value "$@"; connect="$2"; shift 2 ;;
        --paths-prefix) need_value "$@"; prefix="$2"; shift 2 ;;
        --add) add=1; shift ;;
        --force) force=1; shift ;;
        -h | --help) usage; exit 0 ;;
        *) die "unknown argument: $1 (see --help)" ;;
    esac
done

[[ -n "$site" ]] || die "--site is required (see --help)"
[[ -n "$out" ]] || die "--out is required (see --help)"
((add == 0 || force == 0)) || die "--add and --force exclude each other"
command -v openssl >/dev/null || die "openssl is not installed"

chunk_re='^[A-Za-z0-9_-]{1,64}$'
check_chunk() {
    [[ "$2" =~ $chunk_re ]] || die "$1 '$2' is not a loggrip key chunk ([A-Za-z0-9_-]{1,64})"
}
check_chunk site "$site"
for m in "${edges[@]}"; do check_chunk machine "$m"; done
for o in "${operators[@]}"; do check_chunk operator "$o"; done
[[ "$days" =~ ^[1-9][0-9]{0,4}$ ]] || die "--days must be a positive number of days"
[[ "$ca_days" =~ ^[1-9][0-9]{0,4}$ ]] || die "--ca-days must be a positive number of days"
for h in "${router_names[@]}"; do
    [[ "$h" =~ ^[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?$ ]] || die "bad --router-name '$h'"
done
for ip in "${router_ips[@]}"; do
    [[ "$ip" =~ ^[0-9A-Fa-f:.]{2,39}$ ]] || die "bad --router-ip '$ip'"
done
endpoint_re='^tls/[][A-Za-z0-9.:_-]+:[0-9]{1,5}$'
[[ -n "$connect" ]] || connect="$listen"
for e in "$listen" "$connect"; do
    [[ "$e" =~ $endpoint_re ]] || die "endpoint '$e' must look like tls/HOST:PORT"
done

mkdir -p "$out"
out="$(cd "$out" && pwd)"
[[ -n "$prefix" ]] || prefix="$out"
[[ "$prefix" == /* ]] || die "--paths-prefix must be an absolute path"
[[ "$prefix" =~ ^[A-Za-z0-9/._-]+$ ]] || die "--paths-prefix may hold only [A-Za-z0-9/._-]"
prefix="${prefix%/}"

if [[ -e "$out/ca/ca.key" ]]; then
    if ((force)); then
        echo "pki.sh: --force: replacing the CA in $out (old certificates stop working)" >&2
        rm -rf "${out:?}/ca" "${out:?}/router" "${out:?}/edges" "${out:?}/operators" "${out:?}/zenoh"
    elif ((!add)); then
        die "$out/ca/ca.key exists: --add issues more certificates with it, --force replaces it"
    fi
elif ((add)); then
    die "--add: there is no CA in $out/ca"
fi
mkdir -p "$out/ca" "$out/router" "$out/edges" "$out/operators" "$out/zenoh"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

new_key() {
    # ECDSA P-256 in PKCS#8 PEM ("BEGIN PRIVATE KEY"), as rustls and zenoh read it.
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
    chmod 600 "$1"
}

serial() {
    echo "0x$(openssl rand -hex 16)"
}

make_ca() {
    new_key "$out/ca/ca.key"
    cat >"$work/ca.cnf" <<EOF
[req]
distinguished_name = dn
prompt = no
[dn]
O = loggrip
OU = $site
CN = loggrip $site CA
[v3_ca]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EOF
    openssl req -new -x509 -config "$work/ca.cnf" -extensions v3_ca -key "$out/ca/ca.key" \
        -sha256 -days "$ca_days" -set_serial "$(serial)" -out "$out/ca/ca.crt"
    chmod 644 "$out/ca/ca.crt"
    echo "pki.sh: CA $out/ca/ca.crt (CN loggrip $site CA, $ca_days days)" >&2
}

# issue BASE CN EKU [SAN]: BASE.key and BASE.crt signed by the site CA.
issue() {
    local base="$1" cn="$2" eku="$3" san="${4:-}"
    new_key "$base.key"
    cat >"$work/leaf.cnf" <<EOF
[req]
distinguished_name = dn
prompt = no
[dn]
O = loggrip
OU = $site
CN = $cn
[leaf]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = $eku
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
EOF
    if [[ -n "$san" ]]; then
        echo "subjectAltName = $san" >>"$work/leaf.cnf"
    fi
    openssl req -new -config "$work/leaf.cnf" -key "$base.key" -out "$work/leaf.csr"
    openssl x509 -req -in "$work/leaf.csr" -CA "$out/ca/ca.crt" -CAkey "$out/ca/ca.key" \
        -set_serial "$(serial)" -sha256 -days "$days" -extfile "$work/leaf.cnf" \
        -extensions leaf -out "$base.crt" 2>/dev/null
    chmod 644 "$base.crt"
    openssl verify -CAfile "$out/ca/ca.crt" "$base.crt" >/dev/null ||
        die "the new certificate $base.crt does not verify"
    echo "pki.sh: issued $base.crt (CN $cn, $days days)" >&2
}

if [[ ! -e "$out/ca/ca.key" ]]; then
    make_ca
fi

if [[ ! -e "$out/router/router.crt" ]]; then
    san="IP:127.0.0.1, DNS:localhost"
    for h in "${router_names[@]}"; do san="$san, DNS:$h"; done
    for ip in "${router_ips[@]}"; do san="$san, IP:$ip"; done
    # clientAuth too: a router may connect to another site router with the same certificate.
    issue "$out/router/router" "router.$site" "serverAuth, clientAuth" "$san"
elif ((${#router_names[@]} + ${#router_ips[@]} > 0)); then
    echo "pki.sh: $out/router/router.crt exists: --router-name/--router-ip ignored" >&2
fi

for m in "${edges[@]}"; do
    if [[ -e "$out/edges/$m.crt" ]]; then
        echo "pki.sh: $out/edges/$m.crt exists: kept" >&2
    else
        issue "$out/edges/$m" "edge.$site.$m" "clientAuth"
    fi
done
for o in "${operators[@]}"; do
    if [[ -e "$out/operators/$o.crt" ]]; then
        echo "pki.sh: $out/operators/$o.crt exists: kept" >&2
    else
        issue "$out/operators/$o" "operator.$site.$o" "clientAuth"
    fi
done

# Every identity present in DIR (this run's and earlier ones'), sorted.
all_edges=()
all_operators=()
shopt -s nullglob
for f in "$out"/edges/*.crt; do
    n="$(basename "$f" .crt)"
    [[ "$n" =~ $chunk_re ]] && all_edges+=("$n")
done
for f in "$out"/operators/*.crt; do
    n="$(basename "$f" .crt)"
    [[ "$n" =~ $chunk_re ]] && all_operators+=("$n")
done
shopt -u nullglob

# ---- Zenoh configs ----

# quoted_list A B C -> "A", "B", "C"
quoted_list() {
    local first=1 x
    for x in "$@"; do
        ((first)) || printf ', '
        printf '"%s"' "$x"
        first=0
    done
}

common_tail() {
    cat <<'EOF'
  scouting: {
    // Never multicast, never gossip: every link is an explicit, authenticated TLS endpoint.
    multicast: { enabled: false },
    gossip: { enabled: false },
  },
EOF
}

# client_config FILE WHO CERT_BASE: an edge's or operator's config.
client_config() {
    local file="$1" who="$2" base="$3"
    cat >"$file" <<EOF
// $who: a client of site $site's router over mutual TLS.
// Written by deploy/pki.sh; see docs/security-transport.md.
{
  mode: "client",
  listen: { endpoints: [] },
  connect: {
    endpoints: ["$connect"],
    // Keep trying: the radio link to the router comes and goes.
    timeout_ms: -1,
    exit_on_failure: false,
  },
$(common_tail)
  transport: {
    link: {
      // TLS only: a tcp/ endpoint (from a file or --connect) cannot open a link.
      protocols: ["tls"],
      tls: {
        // The site CA: the router's certificate must chain to it (zenoh also trusts the
        // WebPKI roots for servers: keep router names private to the site).
        root_ca_certificate: "$prefix/ca/ca.crt",
        enable_mtls: true,
        connect_certificate: "$prefix/$base.crt",
        connect_private_key: "$prefix/$base.key",
        // The connect endpoint's host must be in the router certificate's names.
        verify_name_on_connect: true,
        close_link_on_expiration: true,
      },
    },
  },
}
EOF
}

# acl_edge MACHINE: the rules of one edge (ingress: what it may send; egress: what the router
# may pass to it).
acl_edge_rules() {
    local m="$1" k="loggrip/$site/$1"
    cat <<EOF
      {
        id: "edge-$m-publish",
        permission: "allow",
        flows: ["ingress"],
        messages: ["put"],
        key_exprs: ["$k/status", "$k/detections", "$k/candidates", "$k/events", "$k/camera/jpeg", "$k/cloud"],
      },
      {
        id: "edge-$m-serve-commands",
        permission: "allow",
        flows: ["ingress"],
        messages: ["declare_queryable", "reply"],
        key_exprs: ["$k/command"],
      },
      {
        id: "edge-$m-alive",
        permission: "allow",
        flows: ["ingress"],
        messages: ["liveliness_token"],
        key_exprs: ["$k/alive"],
      },
      {
        id: "edge-$m-hear-operators",
        permission: "allow",
        flows: ["ingress"],
        messages: ["declare_subscriber"],
        key_exprs: ["$k/operator/heartbeat"],
      },
      {
        id: "edge-$m-receive",
        permission: "allow",
        flows: ["egress"],
        messages: ["query", "put"],
        key_exprs: ["$k/command", "$k/operator/heartbeat"],
      },
      {
        // Who subscribes to what: a client publisher sends only where the router has declared
        // a matching subscriber, and the router declares an operator's own key expression
        // (loggrip/SITE/** or loggrip/**), so a narrower rule here silences the edge.
        id: "edge-$m-learn-subscribers",
        permission: "allow",
        flows: ["egress"],
        messages: ["declare_subscriber"],
        key_exprs: ["loggrip/**"],
      },
EOF
}

operator_rules() {
    local s="loggrip/$site"
    cat <<EOF
      {
        id: "operators-watch",
        permission: "allow",
        flows: ["ingress"],
        messages: ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
        key_exprs: ["loggrip/**"],
      },
      {
        id: "operators-command",
        permission: "allow",
        flows: ["ingress"],
        messages: ["query"],
        key_exprs: ["$s/*/command"],
      },
      {
        id: "operators-heartbeat",
        permission: "allow",
        flows: ["ingress"],
        messages: ["put"],
        key_exprs: ["$s/*/operator/heartbeat"],
      },
      {
        // What the edges publish, their liveliness, and who subscribes (an operator's heartbeat
        // publisher sends only once it knows the edge listens).
        id: "operators-receive",
        permission: "allow",
        flows: ["egress"],
        messages: ["put", "liveliness_token", "declare_subscriber"],
        key_exprs: ["loggrip/**"],
      },
      {
        id: "operators-replies",
        permission: "allow",
        flows: ["egress"],
        messages: ["reply"],
        key_exprs: ["$s/*/command"],
      },
EOF
}

router_config() {
    local file="$1" m
    {
        cat <<EOF
// Site $site's router: edges and operators connect to it over mutual TLS; its access control
// decides, by certificate common name, who may send what. Written by deploy/pki.sh for the
// certificates in its --out directory; see docs/security-transport.md.
//   loggrip-operator router --config router.json5
{
  mode: "router",
  listen: { endpoints: ["$listen"] },
  connect: { endpoints: [] },
$(common_tail)
  transport: {
    link: {
      // Every machine's candidates leave the router on each operator's one link: room for
      // tens of machines at 15 Hz (zenoh's default: 2 batches, a droppable message dropped
      // after 1 ms; docs/load.md).
      tx: { queue: {
        size: { interactive_high: 16 },
        congestion_control: { drop: { wait_before_drop: 10000 } },
      } },
      protocols: ["tls"],
      tls: {
        // Client certificates must chain to the site CA (and only to it).
        root_ca_certificate: "$prefix/ca/ca.crt",
        listen_certificate: "$prefix/router/router.crt",
        listen_private_key: "$prefix/router/router.key",
        enable_mtls: true,
        verify_name_on_connect: true,
        close_link_on_expiration: true,
      },
    },
  },
  access_control: {
    enabled: true,
    // Whatever no rule allows is denied, to everyone: a client without a matching
    // certificate common name can connect to nothing, send nothing, receive nothing.
    default_permission: "deny",
    rules: [
EOF
        for m in "${all_edges[@]}"; do acl_edge_rules "$m"; done
        if ((${#all_operators[@]} > 0)); then operator_rules; fi
        echo "    ],"
        echo "    subjects: ["
        for m in "${all_edges[@]}"; do
            echo "      { id: \"edge-$m\", cert_common_names: [\"edge.$site.$m\"], link_protocols: [\"tls\"] },"
        done
        if ((${#all_operators[@]} > 0)); then
            local cns=()
            for m in "${all_operators[@]}"; do cns+=("operator.$site.$m"); done
            echo "      { id: \"operators\", cert_common_names: [$(quoted_list "${cns[@]}")], link_protocols: [\"tls\"] },"
        fi
        echo "    ],"
        echo "    policies: ["
        for m in "${all_edges[@]}"; do
            echo "      {"
            echo "        id: \"edge-$m\","
            echo "        subjects: [\"edge-$m\"],"
            echo "        rules: [\"edge-$m-publish\", \"edge-$m-serve-commands\", \"edge-$m-alive\", \"edge-$m-hear-operators\", \"edge-$m-receive\", \"edge-$m-learn-subscribers\"],"
            echo "      },"
        done
        if ((${#all_operators[@]} > 0)); then
            echo "      {"
            echo "        id: \"operators\","
            echo "        subjects: [\"operators\"],"
            echo "        rules: [\"operators-watch\", \"operators-command\", \"operators-heartbeat\", \"operators-receive\", \"operators-replies\"],"
            echo "      },"
        fi
        echo "    ],"
        echo "  },"
        echo "}"
    } >"$file"
}

umask 022
router_config "$out/zenoh/router.json5"
for m in "${all_edges[@]}"; do
    client_config "$out/zenoh/edge-$m.json5" "Edge $m (CN edge.$site.$m)" "edges/$m"
done
for o in "${all_operators[@]}"; do
    client_config "$out/zenoh/operator-$o.json5" "Operator station $o (CN operator.$site.$o)" "operators/$o"
done
echo "pki.sh: configs in $out/zenoh/ (router: ${#all_edges[@]} edges, ${#all_operators[@]} operators)" >&2
