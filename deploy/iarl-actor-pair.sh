#!/usr/bin/env bash
# One actor container = one simulated drone actor + its own expert, under one name.
#
#   iarl-actor-pair <expert args...> -- <actor args...>
#
# The name is appended as `--actor NAME` to both commands, so the actor asks exactly its own expert
# (iarl/<run>/expert/NAME). SIGTERM/SIGINT are passed to both; when either process exits the other is stopped and
# the container exits with the first one's code, so `restart: on-failure` restarts the pair together.
#
# Slots (deploy/README.md, "The compose cluster"): the one-shot `secrets` service makes, in the actors' folder
# $IARL_SECRETS_DIR/actors (default /secrets/actors), the logins actor<k>/expert<k> of IARL_ACTOR_SLOTS slots and
# a lock file slot<k>.lock each. A replica claims the first slot k whose lock it can take (flock, held by a small
# child until the pair exits; every replica mounts the same folder, so two replicas never hold one slot, on any
# network), is named actor<k>, and logs in as actor<k> and expert<k> (--user/--password-file, never a password on
# a command line) with the learner's public key (--learner-key). No free slot: exit code 3.
# IARL_DRONE_SLOTS=D (the compose file: 1) keeps the last D slots for real drones (deploy/README.md, "Attach a
# real drone"): replicas claim only slots 0..N-D-1 of the N made, so no `--scale actor=...` takes a drone's login.
# With IARL_ACTOR_SLOT_STRIDE=S (host networking, deploy/docker-compose.ci.yml, where replicas share the host's
# ports) the pair also serves its --metrics-port values plus S*k (S=10: slot 1 of 9102/9103 is 9112/9113).
#
# IARL_INSECURE=1: no logins (the insecure cluster, said on every start); the name is still the slot's, or
# $IARL_ACTOR_NAME, or without a slots folder the container's hostname sanitised to what iarl accepts as a name
# (1-64 of A-Z a-z 0-9 _ -). IARL_ACTOR_NAME needs IARL_INSECURE=1: a secure replica has the name of its login.
set -uo pipefail

sanitise() { printf '%s' "$1" | tr -c 'A-Za-z0-9_-' '_' | cut -c1-64; }
case "${IARL_INSECURE:-0}" in
  0 | "") secure=1 ;;
  1) secure=0 ;;
  *)
    echo "iarl-actor-pair: IARL_INSECURE must be 0 (the default: secure) or 1, not '${IARL_INSECURE}'" >&2
    exit 2
    ;;
esac
drone_slots="${IARL_DRONE_SLOTS:-0}"
case "$drone_slots" in
  "" | *[!0-9]*)
    echo "iarl-actor-pair: IARL_DRONE_SLOTS must be a number of slots kept for drones (0 or more), not" \
      "'${IARL_DRONE_SLOTS}'" >&2
    exit 2
    ;;
esac
slots_dir="${IARL_SECRETS_DIR:-/secrets}/actors"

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

holder_pid="" slot="" name=""
if [ -n "${IARL_ACTOR_NAME:-}" ]; then
  if [ "$secure" = 1 ]; then
    echo "iarl-actor-pair: IARL_ACTOR_NAME needs IARL_INSECURE=1: a replica of the secure cluster is named" \
      "after the login slot it claims (actor<k>)" >&2
    exit 2
  fi
  name="$(sanitise "$IARL_ACTOR_NAME")"
elif [ -e "$slots_dir/slot0.lock" ]; then
  # the holder takes the first free lock below the drones' slots, prints its slot and keeps the lock until it is
  # stopped or the pair dies
  exec 3< <(exec python3 -c '
import fcntl, os, sys, time
d, reserved = sys.argv[1], int(sys.argv[2])
n = 0
while os.path.exists(os.path.join(d, f"slot{n}.lock")):
    n += 1
limit = max(0, n - reserved)
for k in range(limit):
    fd = os.open(os.path.join(d, f"slot{k}.lock"), os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        continue
    print(k, flush=True)
    while True:
        time.sleep(3600)
print(f"none {limit} {n}", flush=True)
' "$slots_dir" "$drone_slots")
  holder_pid=$!
  read -r answer <&3 || answer=""
  case "$answer" in
    "" | *[!0-9]*)
      wait "$holder_pid" 2>/dev/null
      read -r _ limit made <<<"$answer"
      kept=""
      if [ "${made:-0}" -gt "${limit:-0}" ] 2>/dev/null; then
        kept=" (slots $limit..$((made - 1)) of the $made are kept for drones: IARL_DRONE_SLOTS=$drone_slots)"
      fi
      echo "iarl-actor-pair: all ${limit:-?} actor replica slots in $slots_dir are taken$kept: raise" \
        "IARL_ACTOR_SLOTS (the secrets service makes that many logins) and run docker compose up again" >&2
      exit 3
      ;;
  esac
  slot=$answer
  name="actor$slot"
  echo "iarl-actor-pair: slot $slot" >&2
elif [ "$secure" = 1 ]; then
  echo "iarl-actor-pair: no actor slots in $slots_dir (slot0.lock): the compose service 'secrets' makes them" \
    "before the actors start (or set IARL_INSECURE=1 for a cluster without logins)" >&2
  exit 2
else
  raw="${HOSTNAME:-}"
  if [ -z "$raw" ] && [ -r /etc/hostname ]; then
    raw="$(cat /etc/hostname)"
  fi
  name="$(sanitise "$raw")"
fi
name="${name:-actor}"

stride="${IARL_ACTOR_SLOT_STRIDE:-0}"
if [ -n "$slot" ] && [ "$stride" -gt 0 ] 2>/dev/null; then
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
fi

if [ "$secure" = 1 ]; then
  for f in "$slots_dir/actor$slot.pw" "$slots_dir/expert$slot.pw" "$slots_dir/learner.pub"; do
    if [ ! -r "$f" ]; then
      echo "iarl-actor-pair: $f is missing or unreadable (the compose service 'secrets' makes it)" >&2
      [ -n "$holder_pid" ] && kill -TERM "$holder_pid" 2>/dev/null
      exit 2
    fi
  done
  expert+=(--user "expert$slot" --password-file "$slots_dir/expert$slot.pw")
  actor+=(--user "actor$slot" --password-file "$slots_dir/actor$slot.pw" --learner-key "$slots_dir/learner.pub")
else
  echo "iarl-actor-pair: INSECURE cluster (IARL_INSECURE=1): actor and expert run without logins or signed" \
    "weights; anyone who reaches the router may answer as this actor's expert or fly it" >&2
fi

# a fresh key for this pair alone (iarl/wire/pair_key.py): the expert answers only queries tagged with it, so a
# session of another replica holding this slot's password (every replica mounts the same logins) cannot starve it
pair_key="$(mktemp "${TMPDIR:-/tmp}/iarl-pair.XXXXXX")"
python3 -c 'import sys; from iarl.wire.pair_key import new_pair_key; new_pair_key(sys.argv[1])' "$pair_key" || exit 2

echo "iarl-actor-pair: actor and expert named $name" >&2
iarl "${expert[@]}" --actor "$name" --pair-key "$pair_key" &
expert_pid=$!
iarl "${actor[@]}" --actor "$name" --pair-key "$pair_key" &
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
rm -f "$pair_key"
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
