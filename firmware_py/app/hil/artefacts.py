"""The run record of `tt1d hil`: the loop's record directory (``config.yaml``,
``telemetry.csv``, ``events.jsonl``, ``summary.json``) gets the simulator's files from
the run's work directory, ``scenario.yaml`` and ``hil.json`` (the summary).

One list (`RUN_FILES`) says what moves where; `keep_files` writes it into the work
directory as soon as the record exists (`hil_sim.handoff`), so that a simulator whose
controller was killed moves the same files itself. A file that cannot be moved or
written (disk full, the record directory gone) is reported, never raised: it stays in
the work directory, which is then kept.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import yaml

from firmware_py.runtime.records import write_json_atomic
from hil_sim.handoff import move_files, write_handoff

#: (file in the work directory, name in the run record)
RUN_FILES = (
    ("target_view.json", "target_view.json"),
    ("truth.csv", "truth.csv"),
    ("node.yaml", "node.yaml"),
    ("vehicle-scenario.yaml", "vehicle-scenario.yaml"),
    ("simulator.stdout", "simulator.stdout"),
    ("simulator.stderr", "simulator.stderr"),
    ("mavproxy.stdout", "mavproxy.stdout"),
    ("mavproxy/mav.tlog", "mavproxy.tlog"),
)


def run_file_pairs(workdir: Path, record_dir: Path) -> list[tuple[Path, Path]]:
    """(source in ``workdir``, destination in ``record_dir``) of every `RUN_FILES` entry."""
    return [(workdir / name, record_dir / dest) for name, dest in RUN_FILES]


def keep_files(workdir: Path, record_dir: Path) -> str | None:
    """Tell the simulator where the work directory's files go if this process dies
    (``workdir/handoff.json``); the error, or None."""
    try:
        write_handoff(workdir, run_file_pairs(workdir, record_dir))
    except OSError as exc:
        return f"{workdir}: cannot write the handoff file: {exc.strerror or exc}"
    return None


def save_run_record(record_dir: Path, workdir: Path, sc, summary: dict,
                    rendered=None) -> list[str]:
    """Move the simulator's files of ``workdir`` into ``record_dir`` and write
    ``scenario.yaml`` and ``hil.json``; with the rendered camera (``rendered``:
    `firmware_py.app.rendered.make_rendered_source`'s result) also
    ``target_view_rendered.npz``. Returns one line per file that could not be moved
    or written (empty: the record is complete)."""
    errors = move_files(run_file_pairs(workdir, record_dir))
    writes = [("scenario.yaml", lambda p: p.write_text(
        yaml.safe_dump(sc.resolved(), sort_keys=False), encoding="utf-8"))]
    if rendered is not None:
        writes.append(("target_view_rendered.npz", rendered.target.save))
    writes.append(("hil.json", lambda p: write_json_atomic(p, summary)))
    for name, write in writes:
        try:
            write(record_dir / name)
        except OSError as exc:
            errors.append(f"{name} -> {record_dir / name}: {exc.strerror or exc}")
    return errors


def save_in_workdir(workdir: Path, summary: dict) -> None:
    """``hil.json`` in a work directory that is kept (the record failed); best effort."""
    with contextlib.suppress(OSError):
        write_json_atomic(workdir / "hil.json", summary)
