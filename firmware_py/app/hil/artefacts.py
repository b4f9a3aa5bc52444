"""The run record of `tt1d hil`: the loop's record directory (``config.yaml``,
``telemetry.csv``, ``events.jsonl``, ``summary.json``) gets the simulator's files from
the run's work directory, ``scenario.yaml`` and ``hil.json`` (the summary)."""

from __future__ import annotations

import shutil
from pathlib import Path

import yaml

from firmware_py.runtime.records import write_json_atomic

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


def save_run_record(record_dir: Path, workdir: Path, sc, summary: dict,
                    rendered=None) -> None:
    """Move the simulator's files of ``workdir`` into ``record_dir`` and write
    ``scenario.yaml`` and ``hil.json``; with the rendered camera (``rendered``:
    `firmware_py.app.rendered.make_rendered_source`'s result) also ``target_view_rendered.npz``."""
    for name, dest in RUN_FILES:
        if (workdir / name).exists():
            shutil.move(str(workdir / name), str(record_dir / dest))
    if rendered is not None:
        rendered.target.save(record_dir / "target_view_rendered.npz")
    (record_dir / "scenario.yaml").write_text(yaml.safe_dump(sc.resolved(), sort_keys=False))
    write_json_atomic(record_dir / "hil.json", summary)
