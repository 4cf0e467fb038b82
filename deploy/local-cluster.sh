#!/usr/bin/env bash
# deploy/local-cluster.sh -- a real single-node Ray head on this machine, for
# `roilqr run --address ...` and `roilqr submit --address http://127.0.0.1:8265`.
#
#   deploy/local-cluster.sh start  [options]   start the head (idempotent), print the client exports
#   deploy/local-cluster.sh status             up (exit 0) or down (exit 3), addresses, token file
#   deploy/local-cluster.sh env                print the exports a client needs:  eval "$(deploy/local-cluster.sh env)"
#   deploy/local-cluster.sh stop               stop exactly the processes this script started
#
# Options (or environment variables; a flag wins over the variable):
#   --state-dir DIR            ROILQR_CLUSTER_DIR          state: token, pids, logs  [$PWD/.roilqr-cluster]
#   --port N                   ROILQR_RAY_PORT             GCS port                  [6379]
#   --dashboard-port N         ROILQR_DASHBOARD_PORT       dashboard / Jobs API port [8265]
#   --client-server-port N     ROILQR_CLIENT_SERVER_PORT   Ray Client server port    [10001]
#   --agent-port N             ROILQR_AGENT_PORT           dashboard agent HTTP port [52365]
#   --num-cpus N               ROILQR_NUM_CPUS             CPUs the head offers      [nproc]
#   --object-store-memory B    ROILQR_OBJECT_STORE_MEMORY  bytes for the object store [Ray's default]
#   --token-file FILE          ROILQR_AUTH_TOKEN_FILE      use this token file       [STATE/auth_token, generated]
#   --ray-tmpdir DIR           ROILQR_RAY_TMPDIR           Ray's temp root (short!)  [STATE/tmp]
#   --timeout S                ROILQR_START_TIMEOUT        wait this long for the head [90]
#   --grace S                  ROILQR_STOP_GRACE           SIGTERM -> SIGKILL after S seconds [15]
#   ROILQR_RAY: the `ray` executable (default: `ray` on PATH).
#
# Security: everything binds to 127.0.0.1 only, and token authentication stays
# on (RAY_AUTH_MODE=token).  The token lives in STATE/auth_token (mode 0600) and
# is never printed; clients point RAY_AUTH_TOKEN_PATH at it.
#
# Why RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0: on Linux Ray replaces a loopback
# --node-ip-address (and a client's 127.0.0.1 address) with the machine's
# routable IP and binds its gRPC servers to all interfaces.  With this variable
# set to 0 the node IP stays 127.0.0.1 and every server listens on loopback
# only.  Clients need it too, or ray.init("127.0.0.1:PORT") dials the
# routable IP and times out.  The price: no other node can join this head.
#
# `stop` never runs `ray stop` (that kills every Ray process on the machine,
# other people's included).  `ray start --block` runs under setsid, so it leads
# its own session and process group; stop signals that group, then any other
# process of that session and any recorded PID (checked against its start time,
# so a recycled PID is never hit): SIGTERM first, SIGKILL after the grace period.

set -euo pipefail
set +m  # no job control: a background job stays in our process group, so setsid() needs no fork

PROG=${0##*/}
die() { echo "$PROG: $*" >&2; exit 1; }

usage() { sed -n '2,26p' "$0" | sed 's/^# \{0,1\}//'; }

cmd=${1:-}
[ -n "$cmd" ] || { usage >&2; exit 2; }
shift

STATE=${ROILQR_CLUSTER_DIR:-$PWD/.roilqr-cluster}
RAY_PORT=${ROILQR_RAY_PORT:-6379}
DASHBOARD_PORT=${ROILQR_DASHBOARD_PORT:-8265}
CLIENT_SERVER_PORT=${ROILQR_CLIENT_SERVER_PORT:-10001}
AGENT_PORT=${ROILQR_AGENT_PORT:-52365}
NUM_CPUS=${ROILQR_NUM_CPUS:-$(nproc 2>/dev/null || echo 1)}
OBJECT_STORE_MEMORY=${ROILQR_OBJECT_STORE_MEMORY:-}
TOKEN_FILE=${ROILQR_AUTH_TOKEN_FILE:-}
RAY_TMP=${ROILQR_RAY_TMPDIR:-}
START_TIMEOUT=${ROILQR_START_TIMEOUT:-90}
STOP_GRACE=${ROILQR_STOP_GRACE:-15}

while [ $# -gt 0 ]; do
    opt=$1
    case $opt in
        --*=*) val=${opt#*=}; opt=${opt%%=*} ;;
        -h|--help) usage; exit 0 ;;
        *) [ $# -ge 2 ] || die "$opt needs a value"; val=$2; shift ;;
    esac
    shift
    case $opt in
        --state-dir) STATE=$val ;;
        --port) RAY_PORT=$val ;;
        --dashboard-port) DASHBOARD_PORT=$val ;;
        --client-server-port) CLIENT_SERVER_PORT=$val ;;
        --agent-port) AGENT_PORT=$val ;;
        --num-cpus) NUM_CPUS=$val ;;
        --object-store-memory) OBJECT_STORE_MEMORY=$val ;;
        --token-file) TOKEN_FILE=$val ;;
        --ray-tmpdir) RAY_TMP=$val ;;
        --timeout) START_TIMEOUT=$val ;;
        --grace) STOP_GRACE=$val ;;
        *) die "unknown option $opt (see $PROG --help)" ;;
    esac
done

is_uint() { [[ $1 =~ ^[0-9]+$ ]]; }
for v in RAY_PORT DASHBOARD_PORT CLIENT_SERVER_PORT AGENT_PORT NUM_CPUS START_TIMEOUT STOP_GRACE; do
    is_uint "${!v}" || die "$v must be a non-negative integer, got '${!v}'"
done
[ -z "$OBJECT_STORE_MEMORY" ] || is_uint "$OBJECT_STORE_MEMORY" || die "object store memory must be bytes, got '$OBJECT_STORE_MEMORY'"

OLD_UMASK=$(umask)
[ "$cmd" != start ] || mkdir -p "$STATE"
[ ! -d "$STATE" ] || STATE=$(cd "$STATE" && pwd -P)
PID_FILE=$STATE/head.pid      # "PID STARTTIME" of the `ray start --block` session leader
PIDS_FILE=$STATE/head.pids    # "PID STARTTIME COMM", one a line: every process of the head once it was up
INFO_FILE=$STATE/cluster.info # the settings the running head was started with
ENV_FILE=$STATE/env.sh        # the client exports
LOG_FILE=$STATE/head.log      # output of `ray start`
HEADER_FILE=$STATE/.auth-header  # "Authorization: Bearer TOKEN" for curl -H @file (keeps the token out of ps)

# ---------------------------------------------------------------- processes --

# proc_stat PID: set P_STATE, P_SID and P_START from /proc/PID/stat (status 1 if it is gone).
# Builtins only (no fork): stop polls every process on the machine several times a second.
proc_stat() {
    local line rest f
    { read -r line <"/proc/$1/stat"; } 2>/dev/null || return 1
    rest=${line##*) }            # the command name may hold spaces and ')'
    read -r -a f <<<"$rest"      # f[0] state, f[1] ppid, f[2] pgrp, f[3] session, ..., f[19] starttime
    P_STATE=${f[0]} P_SID=${f[3]} P_START=${f[19]}
}

# alive PID STARTTIME: the process exists, is not a zombie, and is the one we recorded.
alive() {
    proc_stat "$1" || return 1
    [ "$P_STATE" != Z ] && [ "$P_STATE" != X ] && [ "$P_START" = "$2" ]
}

# session_members SID LEADER_START: "PID STARTTIME" of the live processes of session SID
# that started no earlier than its leader (so none is a recycled PID).
session_members() {
    local sid=$1 lstart=$2 d pid
    [ "$sid" -gt 1 ] 2>/dev/null || return 0
    proc_stat $$ && [ "$P_SID" = "$sid" ] && return 0  # never our own session
    for d in /proc/[0-9]*; do
        pid=${d#/proc/}
        proc_stat "$pid" || continue
        [ "$P_SID" = "$sid" ] || continue
        [ "$P_STATE" != Z ] && [ "$P_STATE" != X ] || continue
        [ "$P_START" -ge "$lstart" ] || continue
        echo "$pid $P_START"
    done
    return 0
}

# leader -> "PID STARTTIME" of the recorded head, if its pid file exists.
read_leader() { [ -s "$PID_FILE" ] && read -r LEADER_PID LEADER_START <"$PID_FILE"; }

# head_up: the recorded `ray start --block` process is alive.
head_up() { read_leader && alive "$LEADER_PID" "$LEADER_START"; }

# our_processes -> "PID STARTTIME" of every live process we started.
our_processes() {
    {
        if read_leader; then
            # The session id outlives its leader, and Linux does not hand out a
            # PID that is still in use as a session id, so the session's members
            # are ours -- unless the leader's PID was recycled for a new process.
            if ! proc_stat "$LEADER_PID" || [ "$P_START" = "$LEADER_START" ]; then
                session_members "$LEADER_PID" "$LEADER_START"
            fi
        fi
        if [ -s "$PIDS_FILE" ]; then
            local pid start comm
            while read -r pid start comm; do
                if alive "$pid" "$start"; then echo "$pid $start"; fi
            done <"$PIDS_FILE"
        fi
        return 0
    } | sort -u
}

# --------------------------------------------------------------------- http --

# http_code PATH [PORT] -> HTTP status of GET http://127.0.0.1:PORT/PATH with the token ("000": no answer);
# PORT defaults to the dashboard's.
http_code() {
    local url="http://127.0.0.1:${2:-$DASHBOARD_PORT}$1"
    if command -v curl >/dev/null 2>&1; then
        curl -s -o /dev/null -w '%{http_code}' --max-time 3 -H "@$HEADER_FILE" "$url" 2>/dev/null || true
    else
        "$PYTHON" - "$url" "$TOKEN_FILE" <<'EOF' 2>/dev/null || echo 000
import sys, urllib.request, urllib.error
url, token_file = sys.argv[1:3]
token = open(token_file).read().strip()
req = urllib.request.Request(url, headers={"Authorization": "Bearer " + token})
try:
    print(urllib.request.urlopen(req, timeout=3).status, end="")
except urllib.error.HTTPError as e:
    print(e.code, end="")
EOF
    fi
}

port_busy() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

# ------------------------------------------------------------------- output --

write_env() {
    umask 077
    cat >"$ENV_FILE" <<EOF
export RAY_ADDRESS=127.0.0.1:$RAY_PORT
export RAY_API_SERVER_ADDRESS=http://127.0.0.1:$DASHBOARD_PORT
export RAY_AUTH_MODE=token
export RAY_AUTH_TOKEN_PATH=$TOKEN_FILE
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
export RAY_TMPDIR=$RAY_TMP
export RAY_USAGE_STATS_ENABLED=0
unset RAY_AUTH_TOKEN
EOF
}

load_info() {
    [ -s "$INFO_FILE" ] || return 1
    local key val
    while IFS='=' read -r key val; do
        case $key in
            RAY_PORT|DASHBOARD_PORT|CLIENT_SERVER_PORT|AGENT_PORT|NUM_CPUS|TOKEN_FILE|RAY_TMP|PYTHON) printf -v "$key" '%s' "$val" ;;
        esac
    done <"$INFO_FILE"
}

print_exports() {
    echo "# client environment (also in $ENV_FILE):"
    echo "#   eval \"\$($0 env${STATE_FLAG})\""
    cat "$ENV_FILE"
}

# ---------------------------------------------------------------- commands --

STATE_FLAG=""
[ "$STATE" = "$(pwd -P)/.roilqr-cluster" ] || STATE_FLAG=" --state-dir $STATE"

cmd_status() {
    if head_up; then
        load_info || true
        local code
        code=$(http_code /api/jobs/)
        echo "roilqr local cluster: up"
        echo "  head pid:       $LEADER_PID (session and process group leader; $(our_processes | wc -l) processes)"
        echo "  GCS address:    127.0.0.1:$RAY_PORT"
        echo "  dashboard:      http://127.0.0.1:$DASHBOARD_PORT (Jobs API with the token: HTTP $code)"
        echo "  token file:     $TOKEN_FILE"
        echo "  ray tmpdir:     $RAY_TMP"
        echo "  state dir:      $STATE"
        echo "  log:            $LOG_FILE"
        return 0
    fi
    local left
    left=$(our_processes | wc -l)
    if [ "$left" -gt 0 ]; then
        echo "roilqr local cluster: down (head gone, $left leftover processes: run '$PROG stop')"
    else
        echo "roilqr local cluster: down"
    fi
    return 3
}

cmd_env() {
    head_up || { echo "$PROG: the local cluster is down" >&2; return 3; }
    cat "$ENV_FILE"
}

cmd_start() {
    if head_up; then
        load_info || true
        echo "$PROG: already up (head pid $LEADER_PID)"
        print_exports
        return 0
    fi
    if [ -n "$(our_processes)" ]; then
        echo "$PROG: cleaning up the processes of a previous head" >&2
        cmd_stop >/dev/null
    fi

    local ray
    ray=${ROILQR_RAY:-$(command -v ray || true)}
    [ -n "$ray" ] && [ -x "$ray" ] || die "cannot find the 'ray' executable (install ray[default] or set ROILQR_RAY)"
    command -v setsid >/dev/null || die "setsid (util-linux) is required"
    PYTHON=$(dirname "$ray")/python
    [ -x "$PYTHON" ] || PYTHON=$(command -v python3 || echo python3)

    local p
    for p in "$RAY_PORT" "$DASHBOARD_PORT" "$CLIENT_SERVER_PORT" "$AGENT_PORT"; do
        ! port_busy "$p" || die "port 127.0.0.1:$p is already in use (choose others with --port/--dashboard-port/--client-server-port/--agent-port)"
    done

    umask 077
    if [ -z "$TOKEN_FILE" ]; then
        TOKEN_FILE=$STATE/auth_token
        if [ ! -s "$TOKEN_FILE" ]; then
            # 256 random bits as 64 hex digits, the form `ray get-auth-token --generate` makes.
            od -An -vtx1 -N32 /dev/urandom | tr -d ' \n' >"$TOKEN_FILE.new"
            mv "$TOKEN_FILE.new" "$TOKEN_FILE"
            echo "$PROG: generated a new auth token in $TOKEN_FILE" >&2
        fi
    fi
    [ -s "$TOKEN_FILE" ] || die "token file $TOKEN_FILE is missing or empty"
    TOKEN_FILE=$(cd "$(dirname "$TOKEN_FILE")" && pwd -P)/$(basename "$TOKEN_FILE")
    chmod 600 "$TOKEN_FILE" 2>/dev/null || true
    printf 'Authorization: Bearer %s\n' "$(tr -d ' \r\n' <"$TOKEN_FILE")" >"$HEADER_FILE"

    if [ -z "$RAY_TMP" ]; then
        RAY_TMP=$STATE/tmp
        # Ray's unix sockets live at RAY_TMPDIR/ray/session_<date>_<pid>/sockets/...
        # and a socket path must stay under 107 bytes.
        if [ ${#RAY_TMP} -gt 38 ]; then
            RAY_TMP=$(mktemp -d /tmp/rq-XXXXXX)
            echo "$PROG: $STATE is a long path; Ray's temp dir is $RAY_TMP" >&2
        fi
    fi
    [ ${#RAY_TMP} -le 45 ] || echo "$PROG: warning: ray tmpdir $RAY_TMP is long; Ray's unix socket paths may exceed 107 bytes" >&2
    mkdir -p "$RAY_TMP"
    RAY_TMP=$(cd "$RAY_TMP" && pwd -P)

    {
        echo "RAY_PORT=$RAY_PORT"; echo "DASHBOARD_PORT=$DASHBOARD_PORT"
        echo "CLIENT_SERVER_PORT=$CLIENT_SERVER_PORT"; echo "AGENT_PORT=$AGENT_PORT"
        echo "NUM_CPUS=$NUM_CPUS"; echo "TOKEN_FILE=$TOKEN_FILE"; echo "RAY_TMP=$RAY_TMP"
        echo "PYTHON=$PYTHON"
    } >"$INFO_FILE"
    write_env

    local args=(start --head --block
        --node-ip-address=127.0.0.1 --port "$RAY_PORT"
        --dashboard-host=127.0.0.1 --dashboard-port "$DASHBOARD_PORT" --include-dashboard=true
        --ray-client-server-port "$CLIENT_SERVER_PORT" --dashboard-agent-listen-port "$AGENT_PORT"
        --num-cpus "$NUM_CPUS" --disable-usage-stats)
    [ -z "$OBJECT_STORE_MEMORY" ] || args+=(--object-store-memory "$OBJECT_STORE_MEMORY")

    rm -f "$PIDS_FILE"
    (
        # The head's environment: token auth on, read from the token file only.
        unset RAY_AUTH_TOKEN RAY_ADDRESS RAY_API_SERVER_ADDRESS
        export RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH="$TOKEN_FILE"
        export RAY_USAGE_STATS_ENABLED=0 RAY_TMPDIR="$RAY_TMP"
        export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
        # Job entrypoints (`roilqr run ...`, `python ...`) run with the head's PATH:
        # put the environment that holds `ray` first.
        PATH=$(dirname "$ray"):$PATH
        export PATH
        # SIGTERM tears the node down at once instead of draining it for 30 s.
        export RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S=${RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S:-0}
        cd "$STATE"
        umask "$OLD_UMASK"
        exec setsid "$ray" "${args[@]}" </dev/null >"$LOG_FILE" 2>&1
    ) &
    local pid=$! start="" i
    for i in $(seq 50); do   # until setsid() has run in the child
        proc_stat "$pid" || die "ray start exited at once; see $LOG_FILE"
        if [ "$P_SID" = "$pid" ]; then start=$P_START; break; fi
        sleep 0.1
    done
    [ -n "$start" ] || { kill -TERM "$pid" 2>/dev/null || true; die "setsid did not make ray start a session leader"; }
    echo "$pid $start" >"$PID_FILE"

    echo "$PROG: starting a Ray head (pid $pid, GCS 127.0.0.1:$RAY_PORT, dashboard 127.0.0.1:$DASHBOARD_PORT, $NUM_CPUS CPUs) ..." >&2
    local deadline=$((SECONDS + START_TIMEOUT)) code=000 agent=000
    while :; do
        if ! alive "$pid" "$start"; then
            echo "$PROG: ray start exited before the head was up; the end of $LOG_FILE:" >&2
            tail -n 30 "$LOG_FILE" >&2 || true
            cmd_stop >/dev/null 2>&1 || true
            return 1
        fi
        if grep -q "Ray runtime started" "$LOG_FILE" 2>/dev/null; then
            code=$(http_code /api/jobs/)
            # The Jobs API answers before the head's job agent is up, and a submission in between fails
            # ("No available agent to submit job"): wait for the agent's HTTP server too (any answer).  The
            # agent registers its address just after its server starts; roilqr submit retries over that gap.
            agent=$(http_code /api/job_agent/jobs/roilqr-probe/logs "$AGENT_PORT")
            [ "$code" = 200 ] && [ "$agent" != 000 ] && break
        fi
        if [ $SECONDS -ge $deadline ]; then
            echo "$PROG: the head did not come up within ${START_TIMEOUT}s (Jobs API: HTTP $code, job agent: HTTP $agent); stopping it. The end of $LOG_FILE:" >&2
            tail -n 30 "$LOG_FILE" >&2 || true
            cmd_stop >/dev/null 2>&1 || true
            return 1
        fi
        sleep 0.5
    done

    # Record every process of the head, so stop can find them even if one leaves the session.
    local mpid mstart comm
    : >"$PIDS_FILE"
    while read -r mpid mstart; do
        comm=$(cat "/proc/$mpid/comm" 2>/dev/null || echo '?')
        echo "$mpid $mstart $comm" >>"$PIDS_FILE"
    done < <(session_members "$pid" "$start")

    echo "$PROG: up: $(wc -l <"$PIDS_FILE") processes recorded in $PIDS_FILE"
    echo "  GCS address:  127.0.0.1:$RAY_PORT"
    echo "  dashboard:    http://127.0.0.1:$DASHBOARD_PORT"
    echo "  token file:   $TOKEN_FILE"
    echo "  submit:       roilqr submit burgers --address http://127.0.0.1:$DASHBOARD_PORT --wait"
    print_exports
}

# signal_all SIG: send SIG to the head's process group and every live process of ours.
signal_all() {
    local sig=$1 pid start
    if read_leader && [ -n "$(session_members "$LEADER_PID" "$LEADER_START")" ]; then
        kill "-$sig" -- "-$LEADER_PID" 2>/dev/null || true
    fi
    while read -r pid start; do
        [ -n "$pid" ] || continue
        if alive "$pid" "$start"; then kill "-$sig" "$pid" 2>/dev/null || true; fi
    done < <(our_processes)
    return 0
}

cmd_stop() {
    if [ ! -s "$PID_FILE" ] && [ ! -s "$PIDS_FILE" ]; then
        echo "$PROG: not running (nothing recorded in $STATE)"
        return 0
    fi
    if [ -z "$(our_processes)" ]; then
        echo "$PROG: not running"
    else
        echo "$PROG: stopping the head (SIGTERM, SIGKILL after ${STOP_GRACE}s) ..." >&2
        signal_all TERM
        local deadline=$((SECONDS + STOP_GRACE))
        while [ -n "$(our_processes)" ] && [ $SECONDS -lt $deadline ]; do sleep 0.25; done
        if [ -n "$(our_processes)" ]; then
            echo "$PROG: $(our_processes | wc -l) processes ignored SIGTERM; sending SIGKILL" >&2
            signal_all KILL
            deadline=$((SECONDS + 10))
            while [ -n "$(our_processes)" ] && [ $SECONDS -lt $deadline ]; do sleep 0.25; done
        fi
        if [ -n "$(our_processes)" ]; then
            echo "$PROG: could not stop: $(our_processes | tr '\n' ' ')" >&2
            return 1
        fi
        echo "$PROG: stopped"
    fi
    [ ! -s "$PIDS_FILE" ] || mv -f "$PIDS_FILE" "$STATE/last.pids"
    rm -f "$PID_FILE" "$ENV_FILE"
}

case $cmd in
    start) cmd_start ;;
    stop) cmd_stop ;;
    status) cmd_status ;;
    env) cmd_env ;;
    -h|--help|help) usage ;;
    *) usage >&2; exit 2 ;;
esac
