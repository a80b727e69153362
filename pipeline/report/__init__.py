"""Report rendering shared by the jobs: Markdown tables, deterministic PNGs, one-file HTML."""

from __future__ import annotations

import base64
import html
import math
import re
from collections.abc import Callable, Sequence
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
    """A number for a table: NaN/None as an em dash, else ``format(value, f'.{digits}{style}')``."""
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
    return format(x, f".{digits}{style}")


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
    head = "| " + " | ".join(h for _, h in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(formats.get(k, fmt_num)(r.get(k)) for k, _ in columns) + " |"
            for r in rows]
    return "\n".join([head, rule, *body])


def save_figure(fig, path: Path) -> Path:
    """Save a matplotlib figure as a byte-reproducible PNG and close it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", metadata={"Software": None}, bbox_inches="tight")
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
             f"- Raw directory: `{section.get('raw_dir')}`"
             + (" (synthetic sample)" if section.get("synthetic_sample") else ""),
             "", "| input file | sha256 |", "|---|---|"]
    lines += [f"| {name} | `{digest}` |" for name, digest in
              sorted(section.get("inputs_sha256", {}).items())]
    lines += ["", "Parameters:", "", "```"]
    lines += [f"{k} = {v}" for k, v in sorted(section.get("parameters", {}).items())]
    lines += ["```", ""]
    return "\n".join(lines)
