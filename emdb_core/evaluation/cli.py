"""``emdb-evaluate``: score a method's predictions on EMDB1 (paper Table 3) or EMDB2 (the global
protocols) against a release (the real EMDB or this project's), without Dagster.

Prints the table as Markdown and writes every per-frame and per-sequence value as one long Parquet
table (protocol, method, sequence, metric, kind, index, value). Predictions: the project format
(``{predictions}/{method}/{subject}/{sequence}.npz``, see emdb_core.evaluation.predictions) or
HybrIK's output layout (``{predictions}/{subject}/{sequence}/hybrIK-out/*.pkl``).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from pathlib import Path

from emdb_core.body.model import SMPL_DIR_ENV, BodyModel
from emdb_core.body.model_files import ModelFileError
from emdb_core.evaluation.results_table import to_table
from emdb_core.evaluation.split_evaluation import FRAME_OF_SPLIT, evaluate_split, folder_sources, split_report
from emdb_core.help_text import plain
from emdb_core.io.artefacts import write_table
from emdb_core.io.errors import InputFileError, one_line_errors
from emdb_core.io.release_reader import SPLITS, sequence_roots

EXAMPLE = """example:
  emdb-evaluate --release data/release --predictions data/predictions --split emdb1 --out emdb1.parquet
"""


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="emdb-evaluate", formatter_class=argparse.RawDescriptionHelpFormatter,
                                 description=plain(__doc__), epilog=EXAMPLE)
    ap.add_argument("--release", type=Path, required=True,
                    help="release root holding P*/{NN}_{name}/P*_{NN}_{name}_data.pkl (EMDB or ours)")
    ap.add_argument("--predictions", type=Path, required=True, help="predictions folder")
    ap.add_argument("--split", choices=SPLITS, required=True,
                    help="emdb1: camera-relative protocol (camera-frame predictions); emdb2: global protocols "
                         "(world-frame predictions); members by the pickles' own flags")
    ap.add_argument("--method", action="append", default=None, metavar="NAME",
                    help="evaluate only this method (repeatable; 'HybrIK' for the HybrIK layout; default: every "
                         "method found)")
    ap.add_argument("--out", type=Path, default=None, help="Parquet file to write (default: "
                    "emdb_evaluation_{split}.parquet in the current folder)")
    ap.add_argument(
        "--smpl-dir",
        default=os.environ.get(SMPL_DIR_ENV, ""),
        help=f"folder of SMPL_{{NEUTRAL,MALE,FEMALE}}.pkl (default: ${SMPL_DIR_ENV} if set, else the embedded "
        "procedural model, whose figures are not comparable to SMPL's)",
    )
    return ap


def main(argv: list[str] | None = None) -> None:
    a = parser().parse_args(argv)
    with one_line_errors("emdb-evaluate", ModelFileError, ValueError):
        if not a.release.is_dir():
            raise InputFileError(a.release, "release root not found")
        if not a.predictions.is_dir():
            raise InputFileError(a.predictions, "predictions folder not found")
        folders = sequence_roots(a.release, a.split)
        if not folders:
            raise InputFileError(a.release, f"no {a.split} sequences (no */*/*_data.pkl with {a.split} set)")
        sources = folder_sources(a.predictions, a.method)
        if not sources:
            raise InputFileError(a.predictions, "no predictions found (project .npz layout or hybrIK-out folders)")
        model_for = functools.lru_cache(maxsize=None)(lambda gender: BodyModel(gender, a.smpl_dir or None))
        results, skipped = evaluate_split(a.split, folders, sources, model_for)
        if not results:
            raise InputFileError(a.predictions, f"no {FRAME_OF_SPLIT[a.split]}-frame prediction of any {a.split} "
                                                f"sequence ({len(skipped)} skipped; {a.split} needs "
                                                f"frame='{FRAME_OF_SPLIT[a.split]}')")
    for line in skipped:
        print(f"emdb-evaluate: {line}", file=sys.stderr)
    out = a.out or Path(f"emdb_evaluation_{a.split}.parquet")
    write_table(out, to_table(results))
    print(split_report(a.split, results, str(a.release)))
    print(f"results: {out}")


if __name__ == "__main__":
    main()
