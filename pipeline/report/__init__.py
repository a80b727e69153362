"""Report rendering shared by the jobs: Markdown tables, deterministic PNGs, one-file HTML."""

from __future__ import annotations

import base64
import html
import math
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import markdown  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

SYNTHETIC_BANNER = ("> **Synthetic sample data.** These results come from the bundled, "
                    "deterministically generated sample, not from field or simulator "
                    "measurements. They show the pipeline working; they are not findings.")

plt.rcParams.update({"figure.dpi": 100, "savefig.dpi": 100, "font.size": 9,
                     "axes.grid": True, "grid.alpha": 0.3, "svg.hashsalt": "fixed"})


def fmt_num(value, digits: int = 4, style: str = "g") -> str:
    """A number for a table: NaN/None as an em dash, else ``format(value, f'.{digits}{style}')``
    without the sign of a value that rounds to zero (-1e-12 is '0.00', not '-0.00')."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    try:
        x = float(value)
    except (TypeError, ValueError):
        return str(value)
    if math.isnan(x):
        return "—"
    text = format(x, f".{digits}{style}")
    if text.startswith("-") and float(text) == 0:
        return text[1:]
    return text


def md_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]],
             formats: dict[str, Callable] | None = None) -> str:
    """A Markdown table of ``rows`` with (key, header) ``columns``.

    Parameters
    ----------
    rows : records (dicts).
    columns : (key, header) pairs in display order.
    formats : key -> function turning a value into text (default :func:`fmt_num`).
    """
    formats = formats or {}

    def cell(text: str) -> str:  # a "|" in a cell (|d|) would end it: escaped, as GFM reads
        return text.replace("|", "\\|")

    head = "| " + " | ".join(cell(h) for _, h in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(cell(formats.get(k, fmt_num)(r.get(k))) for k, _ in columns)
            + " |" for r in rows]
    return "\n".join([head, rule, *body])


def save_figure(fig, path: Path) -> Path:
    """Save a matplotlib figure as a byte-reproducible PNG and close it.

    The layout is the figure's own (every figure calls ``tight_layout``); no
    ``bbox_inches="tight"``, which drew each figure once more to crop its margin (the
    study report's five figures at 100M rows: 3.24 and 3.50 s with it, 2.94 and 2.83
    s without, two rounds each)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", metadata={"Software": None})
    plt.close(fig)
    return path


_IMG = re.compile(r'<img alt="([^"]*)" src="([^"]+\.png)"\s*/?>')


def markdown_to_html(md_text: str, base_dir: Path, title: str) -> str:
    """Self-contained HTML from the report's Markdown: figures embedded as data URIs."""
    body = markdown.markdown(md_text, extensions=["tables", "fenced_code", "sane_lists"])

    def embed(match: re.Match) -> str:
        data = base64.b64encode((base_dir / match.group(2)).read_bytes()).decode()
        return f'<img alt="{match.group(1)}" src="data:image/png;base64,{data}"/>'

    body = _IMG.sub(embed, body)
    style = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;"
             "padding:0 1em;line-height:1.45;color:#222}table{border-collapse:collapse;"
             "margin:1em 0;font-size:.9em}th,td{border:1px solid #ccc;padding:.25em .6em;"
             "text-align:right}th{background:#f3f3f3}td:first-child,th:first-child"
             "{text-align:left}img{max-width:100%}blockquote{background:#fff4d6;"
             "border-left:4px solid #e0a800;margin:1em 0;padding:.5em 1em}code{background:"
             "#f5f5f5;padding:0 .2em}")
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{style}</style></head>\n"
            f"<body>\n{body}\n</body></html>\n")


STAGING_PREFIX = ".staging-"
STAGING_LOCK = ".in-use"
"""A file in each staging directory, locked (flock) while its job renders."""
PROBE_PREFIX = ".write-probe-"


def _writable_dir(directory: Path, role: str) -> Path:
    """``directory``, created if missing, after checking a file can be written in it.

    Raises
    ------
    PipelineError
        The directory cannot be created or written (named with its ``role``).
    """
    from pipeline.warehouse import PipelineError

    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=directory, prefix=PROBE_PREFIX)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise PipelineError(f"{directory}: {role} cannot be written "
                            f"({exc.strerror or exc})") from exc
    return directory


def writable_reports_dir(reports_dir: Path) -> Path:
    """``reports_dir``, created if missing, after checking a file can be written in it.

    Raises
    ------
    PipelineError
        The directory cannot be created or written.
    """
    return _writable_dir(reports_dir, "reports directory")


def check_output_dirs(db_path: Path, reports_dir: Path) -> None:
    """Check, before a job builds, that its warehouse's directory (the warehouse, its
    stamp, lock, caches and clean store live there) and its reports directory can be
    written, creating them if missing, and that the warehouse path is free or a DuckDB
    database (:func:`pipeline.warehouse.check_warehouse_path`): a bad ``--db`` or
    ``--reports-dir`` fails with one line naming it, before anything is built or swapped.

    Raises
    ------
    PipelineError
        Either directory cannot be created or written, or the warehouse path holds
        something else.
    """
    from pipeline.warehouse import check_warehouse_path

    _writable_dir(Path(db_path).parent, "warehouse directory")
    check_warehouse_path(db_path)
    writable_reports_dir(reports_dir)


def _remove_stale_stagings(reports_dir: Path) -> None:
    """Remove staging directories left by killed runs: those whose lock file no process
    holds (a lock, unlike a pid, is seen across PID namespaces, e.g. containers sharing
    the reports directory), and write probes older than a minute."""
    import fcntl
    import time

    for stale in reports_dir.glob(f"{PROBE_PREFIX}*"):
        try:
            if time.time() - stale.stat().st_mtime > 60:
                stale.unlink(missing_ok=True)
        except OSError:
            continue
    for stale in reports_dir.glob(f"{STAGING_PREFIX}*"):
        try:
            with open(stale / STAGING_LOCK, "a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                shutil.rmtree(stale, ignore_errors=True)
        except BlockingIOError:  # a live job's
            continue
        except OSError:  # not a directory, or already gone
            if stale.is_file():
                stale.unlink(missing_ok=True)


@dataclass
class StagedReports:
    """Where a job renders its reports (:func:`staged_reports`), and the files they became."""

    path: Path
    written: list[Path] = field(default_factory=list)


@contextmanager
def staged_reports(reports_dir: Path) -> Iterator[StagedReports]:
    """A fresh directory to render a job's reports into (holding a copy of
    ``manifest.json``, which the job updates); on success its files are moved into
    ``reports_dir``, each by an atomic rename (figures first, then the reports that show
    them, the manifest last), and listed in ``written``; on failure it is removed and
    ``reports_dir`` is untouched. So a failed or killed run never leaves a half-written or
    truncated report.

    The staging directory is a ``.staging-<pid>-*`` subdirectory of ``reports_dir`` (the
    renames stay on one file system); one left by a killed run is removed by the next.
    """
    import fcntl

    from pipeline.provenance import read_stamp, write_json
    from pipeline.warehouse import PipelineError

    reports_dir = writable_reports_dir(reports_dir).resolve()
    _remove_stale_stagings(reports_dir)
    # locked before it gets a name the cleanup of other runs looks at
    fresh = Path(tempfile.mkdtemp(prefix=".new", dir=reports_dir))
    lock = open(fresh / STAGING_LOCK, "w")  # noqa: SIM115 (held to the end)
    fcntl.flock(lock, fcntl.LOCK_EX)
    staged = StagedReports(fresh.with_name(f"{STAGING_PREFIX}{os.getpid()}-{fresh.name[4:]}"))
    fresh.rename(staged.path)
    manifest = reports_dir / "manifest.json"
    try:
        original = read_stamp(manifest) or {}
        if original:
            write_json(staged.path / "manifest.json", original)
        yield staged
        files = sorted((p for p in staged.path.rglob("*")
                        if p.is_file() and p.name != STAGING_LOCK),
                       key=lambda p: (p.name == "manifest.json", p.parent == staged.path,
                                      str(p)))
        if not files or not (staged.path / STAGING_LOCK).exists():
            raise PipelineError(f"{staged.path}: the reports being written were removed "
                                "by another process; nothing was moved into place")
        for path in files:
            dest = reports_dir / path.relative_to(staged.path)
            if dest == manifest:
                _merge_manifest(manifest, original, read_stamp(path) or {})
            else:
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(path, dest)
            staged.written.append(dest)
    finally:
        lock.close()
        shutil.rmtree(staged.path, ignore_errors=True)


def _merge_manifest(manifest: Path, original: dict, staged: dict) -> None:
    """Write into ``manifest`` the sections this job changed in its staged copy, over the
    manifest as it is now (another job may have updated its own section meanwhile), under
    an exclusive lock."""
    import fcntl

    from pipeline.provenance import read_stamp, write_json

    changed = {k: v for k, v in staged.items() if original.get(k) != v}
    with open(manifest.with_name(".manifest.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        write_json(manifest, {**(read_stamp(manifest) or {}), **changed})


def write_report(md_text: str, reports_dir: Path, stem: str, title: str) -> tuple[Path, Path]:
    """Write ``<stem>.md`` and the self-contained ``<stem>.html``."""
    reports_dir.mkdir(parents=True, exist_ok=True)
    md_path = reports_dir / f"{stem}.md"
    html_path = reports_dir / f"{stem}.html"
    md_path.write_text(md_text)
    html_path.write_text(markdown_to_html(md_text, reports_dir, title))
    return md_path, html_path


def folded_inputs(section: dict, prefix: str, combined_key: str, pattern: str) -> dict:
    """``section`` with the input hashes of the files under ``prefix`` folded into the one
    combined digest ``section[combined_key]`` (see ``provenance.combined_digest``; every
    file's hash stays in manifest.json), listed as ``pattern``."""
    view = dict(section)
    hashes = section.get("inputs_sha256", {})
    view["inputs_sha256"] = {k: v for k, v in hashes.items() if not k.startswith(prefix)}
    combined = section.get(combined_key)
    if combined:
        view["inputs_sha256"][f"{pattern} ({combined['files']} files; sha256 of the sorted "
                              "'name hash' lines, each file in manifest.json)"] = \
            combined["sha256"]
    return view


def provenance_section(section: dict) -> str:
    """Markdown listing inputs (hashes), parameters, code and package versions."""
    lines = ["## Provenance", "",
             f"- Code version: `{section.get('code_version')}` "
             f"(sources sha256 `{str(section.get('code_sha256'))[:16]}…`)",
             f"- Python {section.get('python')}; packages: " + ", ".join(
                 f"{k} {v}" for k, v in sorted(section.get("packages", {}).items())),
             *([f"- Raw directory: `{section.get('raw_dir')}`"
                + (" (synthetic sample)" if section.get("synthetic_sample") else "")]
               if "raw_dir" in section else []),
             "", "| input | sha256 |", "|---|---|"]
    lines += [f"| {name} | `{digest}` |" for name, digest in
              sorted(section.get("inputs_sha256", {}).items())]
    lines += ["", "Parameters:", "", "```"]
    lines += [f"{k} = {v}" for k, v in sorted(section.get("parameters", {}).items())]
    lines += ["```", ""]
    return "\n".join(lines)
