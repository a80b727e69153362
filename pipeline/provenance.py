"""Provenance: code version, package versions, input hashes, build keys and the manifest."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
from importlib import metadata
from pathlib import Path

from pipeline.config import PROJECT_ROOT

PACKAGES = ("duckdb", "pandas", "numpy", "scipy", "statsmodels", "matplotlib", "pyarrow",
            "Markdown")


def package_versions() -> dict[str, str]:
    """Installed versions of the packages the results depend on."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit() -> str:
    """The checked-out commit of this project, with ``-dirty`` when the code differs from
    it: a changed tracked file or an untracked ``.py``/``.sql`` file under ``pipeline/`` or
    ``sql/`` (what :func:`code_hash` reads; an edited README or config file, an input the
    reports state apart, does not count); 'unknown' outside git, or when the enclosing
    repository is another project's (this code exported into it), whose commit says
    nothing of it."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=PROJECT_ROOT, check=True,
                              capture_output=True, text=True, timeout=10).stdout.strip()
    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != PROJECT_ROOT.resolve():
            return "unknown"
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", "pipeline", "sql")
        untracked = git("ls-files", "--others", "--exclude-standard", "--", "pipeline/*.py",
                        "sql/*.sql")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty or untracked else "")


def text_sha256(text: str) -> str:
    """SHA-256 of a text's UTF-8 bytes (an input that is not a file, e.g. a model)."""
    return hashlib.sha256(text.encode()).hexdigest()


def display_path(path: Path | str | None) -> str | None:
    """A path as outputs state it: relative to the project root when inside it (so the same
    inputs give byte-identical reports and tables in any clone), else absolute."""
    if path is None:
        return None
    resolved = Path(path).resolve()
    try:
        return str(resolved.relative_to(PROJECT_ROOT.resolve()))
    except ValueError:
        return str(resolved)


def code_hash(sources: tuple[str, ...] = ("pipeline", "sql")) -> str:
    """SHA-256 over the Python and SQL sources that decide a job's outputs.

    Parameters
    ----------
    sources : files or folders relative to the project root (folders: every .py/.sql).
    """
    digest = hashlib.sha256()
    files = set()
    for source in sources:
        path = PROJECT_ROOT / source
        if path.is_dir():
            files.update(p for p in path.rglob("*") if p.suffix in {".py", ".sql"})
        elif path.exists():
            files.add(path)
    for path in sorted(files):
        digest.update(str(path.relative_to(PROJECT_ROOT)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def combined_digest(hashes: dict[str, str], prefix: str) -> dict:
    """One SHA-256 over the sorted 'name hash' lines of the files under ``prefix`` (how a
    report states thousands of inputs; each file's hash stays in the manifest).

    Returns
    -------
    ``{"files": count, "sha256": hex digest}``.
    """
    lines = sorted(f"{k} {v}" for k, v in hashes.items() if k.startswith(prefix))
    return {"files": len(lines),
            "sha256": hashlib.sha256("\n".join(lines).encode()).hexdigest()}


def build_key(job: str, input_hashes: dict[str, str], params: dict, extra: dict | None = None,
              sources: tuple[str, ...] = ("pipeline", "sql")) -> str:
    """A key that changes whenever anything deciding the job's outputs changes."""
    payload = {"job": job, "inputs": input_hashes, "params": params,
               "code": code_hash(sources),
               "packages": package_versions(), "extra": extra or {}}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def round_sig(x, digits: int = 12):
    """``x`` rounded to ``digits`` significant digits (stored results: byte-identical reruns
    whatever order parallel aggregation added terms in); None, 0 and non-finite pass."""
    if x is None or not math.isfinite(x) or x == 0:
        return x
    return round(x, digits - int(math.ceil(math.log10(abs(x)))))


def up_to_date_stamp(stamp_path: Path, key: str, outputs: list[Path],
                     manifest: Path | None = None, job: str = "") -> dict | None:
    """The last run's stamp when its build key is ``key`` and every output exists: those of
    ``outputs``, every report file the stamp lists (``outputs`` of the stamp: a deleted
    figure, HTML or manifest is a rerun) and ``job``'s section of ``manifest`` (a manifest
    deleted and rewritten by another job lacks it)."""
    stamp = read_stamp(stamp_path)
    if not stamp or stamp.get("build_key") != key:
        return None
    listed = [Path(p) for p in stamp.get("outputs", [])]
    if not all(Path(p).exists() for p in [*outputs, *listed]):
        return None
    if manifest is not None and job not in (read_stamp(manifest) or {}):
        return None
    return stamp


def read_stamp(path: Path) -> dict | None:
    """The JSON stamp of a job's last successful run, or None."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, payload: dict) -> None:
    """Write JSON deterministically (sorted keys, fixed indent, trailing newline)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True, default=str) + "\n")
    tmp.replace(path)


def update_manifest(path: Path, job: str, section: dict) -> dict:
    """Replace one job's section of ``reports/manifest.json`` and return the whole manifest."""
    manifest = read_stamp(path) or {}
    manifest[job] = section
    write_json(path, manifest)
    return manifest
