"""One run of a stage in its private folder: the worker opens it with the job's entries linked
in (`open_run`), moves what the stage wrote into the job folder while it still owns the job
(`commit_run`), then removes it (`drop_run`); what runs killed mid-way left behind is removed
by `clear_leftovers`. Re-exported by `station.stages`.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from pipeline.stage import write_json
from station.lease import owner_gone
from station.stage_core import read_doc

#: The private folder of one run of a stage: ``.<stage>.tmp-g<generation>-<random>/``.
_RUN_NAME = re.compile(r"^\.(?P<stage>.+)\.tmp-g(?P<gen>\d+)-[^-]+$")
RUN_OWNER = ".owner.json"


def open_run(job_dir: Path, name: str, generation: int, owner: dict[str, Any] | None = None) -> Path:
    """A new private folder for one run of stage ``name`` by the job's owner of ``generation``
    (``job_dir/.<name>.tmp-g<generation>-<random>/``, with ``owner``: its pid, host and boot
    id, in ``.owner.json``), holding a link to each entry of the job folder except the stage's
    own: the stage reads the job through it and writes its outputs into it, where no other run
    can touch them."""
    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    run = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-g{generation}-", dir=job_dir))
    if owner:
        (run / RUN_OWNER).write_text(json.dumps(owner))
    for p in job_dir.iterdir():
        if not p.name.startswith(".") and p.name != name:
            os.symlink(os.path.join("..", p.name), run / p.name, target_is_directory=p.is_dir())
    return run


def commit_run(run: Path, job_dir: Path, name: str, fence: Callable[[], None], failed: bool = False) -> list[str]:
    """Move what a run of stage ``name`` wrote into the job folder; returns the names moved.

    ``fence`` is called first and must raise when this run may no longer commit (its worker
    lost the job); nothing is moved then. A finished run moves every new entry (the stage's
    folder, a report.json it wrote); a ``failed`` one only what the stage keeps of a failure
    (a ``capture-failed-<n>/``), never the stage's folder. An entry replaces the one of that
    name (a folder by renames: the old one is moved aside, then removed). The paths into the
    run folder that the stage recorded in its JSON files are written as paths into the job
    folder."""
    run, job_dir = Path(run), Path(job_dir)
    new = [p for p in sorted(run.iterdir()) if not p.name.startswith(".") and not p.is_symlink()
           and not (failed and p.name == name)]
    if not new:
        return []
    fence()
    for p in new:
        if p.is_dir():
            _unrun_paths(p, run, job_dir)
        dest = job_dir / p.name
        old = None
        if (dest.exists() or dest.is_symlink()) and (p.is_dir() or dest.is_dir()):
            old = job_dir / f".{p.name}.old-{os.getpid()}-{time.time_ns()}"
            os.replace(dest, old)
        os.replace(p, dest)
        if old is not None:
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink(missing_ok=True)
    return [p.name for p in new]


def _unrun_paths(folder: Path, run: Path, job_dir: Path) -> None:
    """Write the paths into ``run`` that the JSON files of ``folder`` hold as paths into ``job_dir``."""
    a, b = json.dumps(str(run))[1:-1], json.dumps(str(job_dir))[1:-1]
    for f in folder.glob("*.json"):
        try:
            text = f.read_text()
        except (OSError, UnicodeDecodeError):
            continue
        if a in text:
            try:
                write_json(f, json.loads(text.replace(a, b)))
            except ValueError:
                continue


def drop_run(run: Path | None) -> None:
    """Remove a run's folder (after its commit, or a run whose result is dropped)."""
    if run is not None:
        shutil.rmtree(run, ignore_errors=True)


def clear_leftovers(job_dir: Path, names: list[str], generation: int, idle_s: float) -> list[str]:
    """Remove what runs killed mid-way left in the job folder; returns the names removed.

    The run folders of earlier owners (generation below ``generation``) whose process is known
    gone (`station.lease.owner_gone`) or that nobody touched for ``idle_s`` (a live run's folder
    is touched by its worker's heartbeat: the folder of a stale worker still running is not
    pulled from under it); and, for the stages of ``names``, the temporary folders from before
    run folders (``.<name>.tmp-<random>``, ``.<name>.old-*`` of an interrupted commit)."""
    job_dir = Path(job_dir)
    gone = []
    for p in job_dir.glob(".*.tmp-*"):
        m = _RUN_NAME.match(p.name)
        if m is None:
            continue
        if int(m["gen"]) >= generation:
            continue
        o = read_doc(p / RUN_OWNER)
        try:
            idle = time.time() - p.lstat().st_mtime
        except OSError:
            continue
        if idle > idle_s or owner_gone(o.get("pid"), o.get("host"), o.get("boot")):
            shutil.rmtree(p, ignore_errors=True)
            gone.append(p.name)
    for name in names:
        for p in list(job_dir.glob(f".{name}.tmp-*")) + list(job_dir.glob(f".{name}.old-*")):
            if _RUN_NAME.match(p.name) is None:
                shutil.rmtree(p, ignore_errors=True)
                gone.append(p.name)
    return gone
