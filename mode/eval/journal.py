"""An evaluation's finished episodes, appended as they land, so that an interrupted evaluation
resumes where it stopped instead of starting over.

A 500-episode LIBERO evaluation takes an hour on a 2-core CPU; a session that ends, a killed
process or a reboot would lose all of it. The journal, `episodes.journal.jsonl` beside
eval_info.json, holds one header line (its format and the fingerprint of the evaluation: the
episode factory and its arguments, the policy folder's files, the episode jobs, the settings and
the package commit) and then one JSON line per finished episode. Episodes are deterministic in
their job (the simulator is seeded by the layout seed, the sampler per episode), so an episode read
back is the one a rerun would give. A journal whose fingerprint differs belongs to another
evaluation: it is kept, renamed aside, and never mixed in. A line torn by a kill mid-write is
skipped. Episodes that failed with an error are not journaled: a resumed evaluation retries them.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

JOURNAL = "episodes.journal.jsonl"
FORMAT = "mode-eval-journal/1"


# What identifies an episode within one evaluation (and what its record copies from its job).
JOB_KEYS = ("task", "seed", "episode", "layout_seed")


def job_key(job: dict) -> tuple:
    return tuple(job[k] for k in JOB_KEYS)


def _folder_digest(folder: Path) -> dict[str, str]:
    """sha256 of each file of a policy folder (config, weights, statistics: a few MB), so that
    retrained weights in the same folder give another fingerprint. Its top level only: the
    evaluation's own output may be a subfolder (mode eval's default <policy>/eval)."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


def fingerprint(factory: str, factory_args: dict[str, Any], jobs: list[dict],
                meta: dict[str, Any], commit: str | None) -> str:
    policy = factory_args.get("policy")
    files = _folder_digest(Path(policy)) if policy and Path(policy).is_dir() else None
    # Each job without its video path: where a video is written does not change the episode.
    episodes = sorted(job_key(j) for j in jobs)
    payload = {"factory": factory, "factory_args": factory_args, "policy_files": files,
               "jobs": episodes, "meta": meta, "commit": commit}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


class EpisodeJournal:
    """The journal of one evaluation in `folder`: `done()` reads what an earlier run of the same
    evaluation finished, `append(record)` adds an episode, `close(remove=True)` removes the
    journal once eval_info.json holds every episode; as a context manager it closes its file and
    keeps the journal (an evaluation cut short)."""

    def __init__(self, folder: Path, fingerprint: str):
        self.path = Path(folder) / JOURNAL
        self.fingerprint = fingerprint
        self._file = None

    def done(self) -> dict[tuple, dict]:
        """The episodes an earlier run of this evaluation finished, by job_key."""
        if not self.path.is_file():
            return {}
        lines = self.path.read_text().splitlines()
        header = _parse(lines[0]) if lines else None
        if not header or header.get("format") != FORMAT or \
                header.get("fingerprint") != self.fingerprint:
            stale = self.path.with_name(f"{JOURNAL}.stale-{os.getpid()}")
            self.path.rename(stale)
            print(f"eval journal {self.path} belongs to another evaluation (another policy, "
                  f"settings, episodes or package): kept as {stale.name}, starting over",
                  file=sys.stderr)
            return {}
        records = (_parse(line) for line in lines[1:])
        return {job_key(r): r for r in records if r is not None}

    def append(self, record: dict) -> None:
        if self._file is None:
            fresh = not self.path.is_file()
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a")
            if fresh:
                self._write({"format": FORMAT, "fingerprint": self.fingerprint})
            elif not self.path.read_text().endswith("\n"):
                self._file.write("\n")                 # after a torn line: start a clean one
        self._write(record)

    def _write(self, obj: dict) -> None:
        self._file.write(json.dumps(obj) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def __enter__(self) -> EpisodeJournal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(remove=False)                       # kept for a resume

    def close(self, remove: bool) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if remove and self.path.is_file():
            self.path.unlink()


def _parse(line: str) -> dict | None:
    try:
        value = json.loads(line)
    except json.JSONDecodeError:
        return None                                    # torn by a kill mid-write
    return value if isinstance(value, dict) else None
