#!/bin/sh
# Build-time caches of the iarl image (deploy/Dockerfile): the 100 scenes and the default gate model G in
# $IARL_CACHE. A copy is kept under KEEP (a BuildKit cache mount), keyed by GATE_FRAMES and by the sha256 of the
# source of every module that `iarl scenarios` and `iarl gate fit` import: a rebuild after a code change
# elsewhere (learner, actor, wire, ...) copies them in seconds; a change that can shape them refits.
#   build-caches.sh KEEP GATE_FRAMES
set -eu
keep="$1"
frames="$2"
key="$(python3 - <<'PY'
import hashlib
import sys
from pathlib import Path

import iarl.expert.gate_fit  # noqa: F401  (what `iarl gate fit` runs)
import iarl.sim.scenarios  # noqa: F401  (what `iarl scenarios` runs)

root = Path(iarl.__file__).resolve().parent
h = hashlib.sha256()
for f in sorted({Path(m.__file__).resolve() for m in list(sys.modules.values()) if getattr(m, "__file__", None)}):
    if f.is_relative_to(root):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
print(h.hexdigest()[:16])
PY
)"
dir="$keep/$key-$frames"
mkdir -p "$IARL_CACHE"
if [ -f "$dir/complete" ]; then
  cp -a "$dir/." "$IARL_CACHE/"
  rm -f "$IARL_CACHE/complete"
  echo "build-caches: scenes and G reused (sources $key, $frames gate frames)"
else
  iarl scenarios
  iarl gate fit --frames "$frames"
  rm -rf "$dir"
  mkdir -p "$dir"
  cp -a "$IARL_CACHE/." "$dir/"
  touch "$dir/complete"
fi
# the simulator's and the MPC's compiled kernels (numba, NUMBA_CACHE_DIR): every process of a container loads them
# instead of compiling them for 10 s of CPU; they depend on the installed sources, so they are never copied
python3 -c "from iarl.expert.mpc import compile_kernels; compile_kernels()"
chmod -R a+rX "$IARL_CACHE"
