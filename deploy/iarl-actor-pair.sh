#!/usr/bin/env bash
# One actor container = one simulated drone actor + its own expert, under one name.
#
#   iarl-actor-pair <expert args...> -- <actor args...>
#
# The name is $IARL_ACTOR_NAME, or else the container's hostname (unique per `--scale` replica), sanitised to
# what iarl accepts as a name (1-64 of A-Z a-z 0-9 _ -), and appended as `--actor NAME` to both commands, so
# the actor asks exactly its own expert (iarl/<run>/expert/NAME). SIGTERM/SIGINT are passed to both; when
# either process exits the other is stopped and the container exits with the first one's code, so
# `restart: on-failure` restarts the pair together.
#
# Host networking (`network_mode: host`, deploy/docker-compose.ci.yml): every replica then shares the host's name
# and ports. With IARL_ACTOR_SLOTS=N the pair claims the first free slot k in 0..N-1 (an abstract unix socket
# `@iarl-actor-slot-k`, per network namespace, held until the pair exits, so two replicas never get one slot),
# is named NAME-k, and serves its --metrics-port values plus IARL_ACTOR_SLOT_STRIDE*k (default 10: slot 1 of
# 9102/9103 is 9112/9113).
set -uo pipefail

raw="${IARL_ACTOR_NAME:-${HOSTNAME:-}}"
if [ -z "$raw" ] && [ -r /etc/hostname ]; then
  raw="$(cat /etc/hostname)"
fi
name="$(printf '%s' "$raw" | tr -c 'A-Za-z0-9_-' '_' | cut -c1-64)"
name="${name:-actor}"

expert=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do
  expert+=("$1")
  shift
done
if [ $# -eq 0 ] || [ ${#expert[@]} -eq 0 ]; then
  echo "usage: iarl-actor-pair <expert args...> -- <actor args...>" >&2
  exit 2
fi
shift # the --
actor=("$@")
if [ ${#actor[@]} -eq 0 ]; then
  echo "usage: iarl-actor-pair <expert args...> -- <actor args...>" >&2
  exit 2
fi

holder_pid=""
slots="${IARL_ACTOR_SLOTS:-0}"
if [ "$slots" -gt 0 ] 2>/dev/null; then
  stride="${IARL_ACTOR_SLOT_STRIDE:-10}"
  slot=""
  for ((k = 0; k < slots; k++)); do
    exec 3< <(exec python3 -c '
import socket, sys, time
s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
try:
    s.bind("\0iarl-actor-slot-" + sys.argv[1])
except OSError:
    print("taken", flush=True)
    sys.exit(1)
print("held", flush=True)
while True:
    time.sleep(3600)
' "$k")
    holder_pid=$!
    read -r answer <&3 || answer=""
    if [ "$answer" = held ]; then
      slot=$k
      break
    fi
    wait "$holder_pid" 2>/dev/null
    holder_pid=""
  done
  if [ -z "$slot" ]; then
    echo "iarl-actor-pair: all $slots slots taken (IARL_ACTOR_SLOTS)" >&2
    exit 3
  fi
  name="${name:0:60}-$slot"
  shift_ports() { # the named array's --metrics-port values, moved to this slot
    local -n argv=$1
    local i
    for ((i = 0; i + 1 < ${#argv[@]}; i++)); do
      if [ "${argv[i]}" = --metrics-port ] && [ "${argv[i + 1]}" -gt 0 ] 2>/dev/null; then
        argv[i + 1]=$((argv[i + 1] + stride * slot))
      fi
    done
  }
  shift_ports expert
  shift_ports actor
  echo "iarl-actor-pair: slot $slot of $slots" >&2
fi

echo "iarl-actor-pair: actor and expert named $name" >&2
iarl "${expert[@]}" --actor "$name" &
expert_pid=$!
iarl "${actor[@]}" --actor "$name" &
actor_pid=$!

signalled=0
stop() { kill -TERM "$expert_pid" "$actor_pid" 2>/dev/null; }
trap 'signalled=1; stop' TERM INT
# a trapped signal interrupts `wait`: wait again until the process is really gone; its exit code -> $reaped
reap() {
  while :; do
    wait "$1" 2>/dev/null
    reaped=$?
    kill -0 "$1" 2>/dev/null || break
  done
}

# wait -n returns when either child exits, or when a trapped signal arrives
wait -n "$expert_pid" "$actor_pid"
first=$?
stop
# the other one gets IARL_STOP_GRACE_S seconds to wind down, then SIGKILL (docker's own stop timeout is longer)
(
  sleep "${IARL_STOP_GRACE_S:-20}" &
  sleeper=$!
  trap 'kill "$sleeper" 2>/dev/null; exit 0' TERM
  wait "$sleeper" && kill -KILL "$expert_pid" "$actor_pid" 2>/dev/null
) &
watchdog=$!
reap "$expert_pid"
reap "$actor_pid"
actor_rc=$reaped
kill -TERM "$watchdog" 2>/dev/null
wait "$watchdog" 2>/dev/null
if [ -n "$holder_pid" ]; then
  kill -TERM "$holder_pid" 2>/dev/null
  wait "$holder_pid" 2>/dev/null
fi
if [ "$signalled" = 1 ]; then
  exit "$actor_rc" # asked to stop: the actor's own exit code (0 for a clean shutdown)
fi
exit "$first"
