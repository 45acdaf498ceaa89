"""`iarl export CHECKPOINT --onnx policy.onnx`: the policy net as ONNX, with its observation layout and action
scaling in the model's metadata (iarl/export.py). Needs the `export` extra: pip install -c constraints.txt -e
'.[export]'."""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

from iarl.config import SEQ_MODES
from services.common import ServiceError, add_sim_flag, run_service, sim_from_flags


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl export", description=__doc__)
    p.add_argument(
        "checkpoint",
        help="a learner checkpoint (<run-dir>/checkpoints/latest.pt) or a study pair's final_weights.npz",
    )
    p.add_argument(
        "--onnx", required=True, metavar="OUT", help="where to write the ONNX model (e.g. policy.onnx)"
    )
    p.add_argument(
        "--seq-mode",
        choices=SEQ_MODES,
        default=None,
        help="the policy's sequence mode, written to the metadata (default: the run's config.json, else chunk)",
    )
    add_sim_flag(p)
    p.set_defaults(sim=None)  # None: the run's own --sim from its config.json; given flags replace it
    p.add_argument("--json", action="store_true", help="print the metadata and the check as JSON")
    return p


def main(args: argparse.Namespace) -> int:
    return run_service("export", lambda stop: _export(args, stop))


def _export(args: argparse.Namespace, _stop: threading.Event) -> int:
    from importlib.util import find_spec

    for module in ("onnx", "onnxruntime"):
        if find_spec(module) is None:
            raise ServiceError(f"iarl export needs {module}: pip install -c constraints.txt -e '.[export]'")
    from iarl.export import ExportError, export_onnx, load_policy

    out = Path(args.onnx)
    if out.is_dir() or not out.parent.is_dir():
        raise ServiceError(f"--onnx {out}: need a file path in an existing folder")
    try:
        source = load_policy(args.checkpoint)
        seq_mode = args.seq_mode or source.seq_mode or "chunk"
        sim = sim_from_flags(args.sim if args.sim is not None else source.sim)
        meta, check = export_onnx(source, out, seq_mode=seq_mode, sim=sim)
    except ExportError as e:
        raise ServiceError(str(e)) from None
    except OSError as e:
        raise ServiceError(f"--onnx {out}: cannot write ({e.strerror or e})") from None
    if args.json:
        print(json.dumps({"onnx": str(out), "metadata": meta, "check": check}, indent=2))
    else:
        print(
            f"wrote {out}: {seq_mode}-mode policy, version {meta['weights_version'] or 'unknown'}, "
            f"algo {meta['algo'] or 'unknown'} ({meta['policy_mode']}); ONNX Runtime's mu within "
            f"{check['max_abs_mu_diff']:.1e} of torch's over {check['steps']} steps"
        )
    return 0
