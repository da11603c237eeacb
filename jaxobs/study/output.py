"""A study's results directory: staged, moved into place at the end, marked by a manifest.

Every file of a run is written into a private staging folder inside ``--out``
(``.jaxobs-staging-*``); only when the run is complete are the files renamed into ``--out``, the
files the previous run's manifest lists that this run did not write are removed (listed in the
new manifest under ``removed``; files named like a study's but in no manifest, e.g. from a run
before manifests, are left and listed under ``not_ours``), and ``manifest.json`` (every file with
its size and SHA-256, and the configuration) is written last. So an interrupted or killed run
leaves the earlier result as it was: a set of files is complete exactly when ``manifest.json``
lists them.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from jaxobs._files import write_text_atomic
from jaxobs._signals import remove_on_forced_exit
from jaxobs._validation import JaxobsError

MANIFEST = "manifest.json"
STAGING_PREFIX = ".jaxobs-staging-"
#: Files a study writes (what an earlier run without a manifest may have left).
STUDY_FILES = ("table1.md", "table2.md", "table2.csv", "results.json", "design_*.json",
               "states_*.png", "states_*.pdf", "*_error.png", "*_error.pdf",
               "error_distribution.png", "error_distribution.pdf", "tradeoff.png", "tradeoff.pdf",
               "consistency.md", "consistency.png", "consistency.pdf")


def check_output_dir(out_dir: str | os.PathLike) -> Path:
    """Create ``out_dir`` if needed and prove it writable, before any work is done."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise JaxobsError(f"--out: {str(out)!r} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise JaxobsError(f"--out: cannot write to {str(out)!r}: {exc.strerror or exc}") from None
    return out


def file_entry(path: Path) -> dict:
    """{"bytes": size, "sha256": hex digest} of one file."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return {"bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def read_manifest(out: Path) -> dict | None:
    """The manifest of ``out`` (None when there is none or it cannot be read)."""
    try:
        return json.loads((out / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


class ResultSet:
    """The outputs of one run: write into ``stage`` (a private folder), then ``commit``."""

    def __init__(self, out: Path):
        self.out = out
        for old in out.glob(STAGING_PREFIX + "*"):  # left by a killed run
            shutil.rmtree(old, ignore_errors=True)
        self.stage = Path(tempfile.mkdtemp(dir=out, prefix=STAGING_PREFIX))
        remove_on_forced_exit(self.stage)

    def write_text(self, name: str, text: str) -> Path:
        path = self.stage / name
        path.write_text(text, encoding="utf-8")
        return path

    def earlier_files(self) -> tuple[set[str], set[str]]:
        """Files of earlier runs in ``out``: (those its manifest lists, others named like a
        study's files but listed by no manifest)."""
        old = read_manifest(self.out)
        listed = set(old.get("files", {})) if isinstance(old, dict) else set()
        named = {p.name for p in self.out.iterdir()
                 if p.is_file() and any(fnmatch.fnmatch(p.name, pat) for pat in STUDY_FILES)}
        return {n for n in listed if (self.out / n).is_file()}, named - listed

    def commit(self, config: dict[str, Any]) -> dict:
        """Move the staged files into ``out``, remove the stale files of the run before (those
        its manifest lists), list other study-like files, write the manifest last."""
        new = sorted(p.name for p in self.stage.iterdir() if p.is_file())
        files = {name: file_entry(self.stage / name) for name in new}
        listed, named = self.earlier_files()
        stale = sorted(listed - set(new))
        (self.out / MANIFEST).unlink(missing_ok=True)  # the old set is no longer complete
        for name in new:
            os.replace(self.stage / name, self.out / name)
        for name in stale:
            (self.out / name).unlink(missing_ok=True)
        manifest = {"complete": True, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    "files": files, "removed": stale, "not_ours": sorted(named - set(new)),
                    "config": config}
        write_text_atomic(self.out / MANIFEST, json.dumps(manifest, indent=1) + "\n")
        self.abandon()
        return manifest

    def abandon(self) -> None:
        """Remove the staging folder (an interrupted or failed run)."""
        shutil.rmtree(self.stage, ignore_errors=True)
        remove_on_forced_exit(self.stage, keep=False)
