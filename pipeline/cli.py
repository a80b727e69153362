"""Command line: arguments in, one-line errors and exit codes out.

Exit codes: 0 success, 2 bad input or failed check (a message names the file and the
problem), 3 an unexpected internal error (set PIPELINE_DEBUG=1 for the traceback).
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path

from pipeline.config import DEFAULT_DB, DEFAULT_REPORTS_DIR, ConfigError
from pipeline.warehouse import PipelineError, ResourceError, out_of_resources, unreadable_input


def _common(parser: argparse.ArgumentParser, raw: bool = True) -> None:
    if raw:
        parser.add_argument("--raw-dir", type=Path, default=None,
                            help="raw input directory (default: data_raw/, or the bundled "
                                 "sample when it holds no data)")
    parser.add_argument("--db", type=Path, default=DEFAULT_DB,
                        help="warehouse file (default: data_clean/warehouse.duckdb)")
    parser.add_argument("--reports-dir", type=Path, default=DEFAULT_REPORTS_DIR,
                        help="report directory (default: reports/)")
    parser.add_argument("--config", type=Path, default=None, help="job parameters (TOML)")
    parser.add_argument("--force", action="store_true",
                        help="rebuild even when inputs, parameters and code are unchanged")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _common(sub.add_parser("calibrate", help="calibrate VT-CPFM fuel models from bus logs"))
    _common(sub.add_parser("study-report", help="analyse the driving-simulator study"))
    _common(sub.add_parser("eco-cacc", help="evaluate the Eco-CACC advisor"), raw=False)
    sample = sub.add_parser("sample-data", help="write the synthetic sample data")
    sample.add_argument("--out-dir", type=Path, default=None,
                        help="target directory (default: data_sample/)")
    return parser


def _dispatch(args) -> None:
    if args.command == "calibrate":
        from pipeline.calibration import run_calibrate
        run_calibrate(args.raw_dir, args.db, args.reports_dir, args.config, args.force)
    elif args.command == "sample-data":
        from pipeline.config import SAMPLE_DIR
        from pipeline.sample_data import write_all_samples
        write_all_samples(args.out_dir or SAMPLE_DIR)
    elif args.command == "study-report":
        from pipeline.study import run_study
        run_study(args.raw_dir, args.db, args.reports_dir, args.config, args.force)
    elif args.command == "eco-cacc":
        from pipeline.eco_cacc_job import run_eco_cacc
        run_eco_cacc(args.db, args.reports_dir, args.config, args.force)


def main(argv: list[str] | None = None) -> int:
    """Run one command; return the process exit code."""
    args = build_parser().parse_args(argv)
    try:
        _dispatch(args)
    except ResourceError as exc:
        print(f"error: out of resources: {exc}", file=sys.stderr)
        return 3
    except (PipelineError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # the last line of defence: one line, not a traceback
        if os.environ.get("PIPELINE_DEBUG"):
            traceback.print_exc()
        first = (str(exc).strip().splitlines() or [""])[0]
        unreadable = unreadable_input(exc)
        if unreadable:  # bad input the checks before the read could not see
            print(f"error: {unreadable}", file=sys.stderr)
            return 2
        if out_of_resources(exc):  # e.g. a worker process's spill files filled the disk
            print(f"error: out of resources: {first}", file=sys.stderr)
            return 3
        print(f"error: internal error ({type(exc).__name__}: {first}); "
              "rerun with PIPELINE_DEBUG=1 for details", file=sys.stderr)
        return 3
    return 0
