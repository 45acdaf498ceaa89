"""`iarl dataset`: the flights a learner archived in `<run-dir>/dataset/` (iarl/dataset.py), one Parquet row per
step. `ls DIR` says what a dataset holds (parts, rows, and per actor its episodes and interventions), `export DIR
--out FILE.parquet` merges it into one file, `merge DIR1 DIR2 ... --out DIR` joins datasets into one folder; rows
are deduplicated by (actor, seq, t) (a chunk archived again after a learner's crash). A bad path is one line and
exit 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl dataset", description=__doc__)
    verbs = p.add_subparsers(dest="dataset_verb", required=True, metavar="ACTION")
    q = verbs.add_parser("ls", help="parts, rows, and per actor its episodes and interventions")
    q.add_argument("dir", help="a dataset folder, e.g. runs/NAME/dataset")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q = verbs.add_parser("export", help="every row of a dataset, deduplicated, in one Parquet file")
    q.add_argument("dir", help="a dataset folder, e.g. runs/NAME/dataset")
    q.add_argument("--out", required=True, metavar="FILE", help="the Parquet file to write")
    q = verbs.add_parser("merge", help="datasets joined into one folder, deduplicated")
    q.add_argument("dirs", nargs="+", help="dataset folders")
    q.add_argument(
        "--out", required=True, metavar="DIR", help="the dataset folder to write the merged part to"
    )
    return p


def main(args: argparse.Namespace) -> int:
    from iarl.dataset import DatasetError

    try:
        return _dispatch(args)
    except DatasetError as e:
        print(f"iarl dataset {args.dataset_verb}: error: {e}", file=sys.stderr)
        return 2


def _dispatch(args: argparse.Namespace) -> int:
    from iarl import dataset

    if args.dataset_verb == "ls":
        s = dataset.summary(Path(args.dir))
        if args.json:
            print(json.dumps(s))
            return 0
        print(f"{args.dir}: {s['parts']} parts, {s['rows']} rows ({s['duplicates']} duplicates dropped)")
        for actor, a in s["actors"].items():
            print(
                f"  {actor}: {a['rows']} rows, {a['episodes']} episodes, {a['interventions']} interventions "
                f"({a['intervened_steps']} steps under the pilot)"
            )
        return 0
    if args.dataset_verb == "export":
        out = Path(args.out)
        if out.is_dir():
            raise dataset.DatasetError(f"--out {out} is a folder: name a .parquet file")
        rows = dataset.export(Path(args.dir), out)
        print(f"{rows} rows to {out}")
        return 0
    rows, n = dataset.merge([Path(d) for d in args.dirs], Path(args.out))
    print(f"{rows} rows from {n} parts to {args.out}")
    return 0
