#!/usr/bin/env bash
# The entrypoint of the compose cluster's router, learner and evaluator: `iarl <args...>` with this service's
# credentials from the folder the one-shot `secrets` service made for it (deploy/README.md, "The compose cluster").
#
#   iarl-login router|learner|evaluator <more iarl args...>
#
#   router     --usrpwd-file and --acl-file           ($IARL_SECRETS_DIR/router/)
#   learner    --user learner, --signing-key          ($IARL_SECRETS_DIR/learner/)
#   evaluator  --user evaluator, --learner-key        ($IARL_SECRETS_DIR/evaluator/)
#
# Passwords are passed as --password-file, never on a command line. IARL_INSECURE=1 runs the service without any
# of them (and the router with --insecure) and says so on every start; nothing else turns security off. A missing
# file is one line and exit code 2, never a silent fallback to an open cluster.
set -euo pipefail

dir="${IARL_SECRETS_DIR:-/secrets}"
verb="${1:-}"
case "$verb" in
  router | learner | evaluator) ;;
  *)
    echo "usage: iarl-login router|learner|evaluator <iarl args...>" >&2
    exit 2
    ;;
esac

case "${IARL_INSECURE:-0}" in
  0 | "") ;;
  1)
    echo "iarl-login: INSECURE cluster (IARL_INSECURE=1): $verb runs without logins, access rules or signed" \
      "weights; anyone who reaches the router may publish weights and fly the drones" >&2
    if [ "$verb" = router ]; then
      exec iarl "$@" --insecure
    fi
    exec iarl "$@"
    ;;
  *)
    echo "iarl-login: IARL_INSECURE must be 0 (the default: secure) or 1, not '${IARL_INSECURE}'" >&2
    exit 2
    ;;
esac

need() { # need FILE...: every one readable, or one line naming the first missing one
  local f
  for f in "$@"; do
    if [ ! -r "$f" ]; then
      echo "iarl-login: $f is missing or unreadable: the compose service 'secrets' makes it before $verb starts" \
        "(docker compose up runs it; or set IARL_INSECURE=1 for a cluster without logins)" >&2
      exit 2
    fi
  done
}

case "$verb" in
  router)
    need "$dir/router/usrpwd.txt" "$dir/router/acl.json5"
    exec iarl "$@" --usrpwd-file "$dir/router/usrpwd.txt" --acl-file "$dir/router/acl.json5"
    ;;
  learner)
    need "$dir/learner/learner.pw" "$dir/learner/learner.key"
    exec iarl "$@" --user learner --password-file "$dir/learner/learner.pw" \
      --signing-key "$dir/learner/learner.key"
    ;;
  evaluator)
    need "$dir/evaluator/evaluator.pw" "$dir/evaluator/learner.pub"
    exec iarl "$@" --user evaluator --password-file "$dir/evaluator/evaluator.pw" \
      --learner-key "$dir/evaluator/learner.pub"
    ;;
esac
