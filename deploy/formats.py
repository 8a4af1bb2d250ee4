"""``python -m deploy.formats CONFIG RUN_DIR JOURNAL_DIR``: whether this udwer's roles can start on a run
directory, every file they would read at start being of the current format. ``udwer run --resume`` runs it
before it starts any role (``deploy.launcher.format_refusal``).

The rule is the roles' own: a learner's recovery reads its checkpoint, log segments and guidance datasets
(:meth:`learner.files.RunFiles.check_formats`), a restarted actor its journal
(:func:`actors.journal.check_formats`); a file of another format raises
:class:`~protocol.records.FormatError` naming the file, the field, its value and the one expected, which
this prints before it exits :data:`~deploy.supervise.BAD_INPUT_EXIT`. Those readers need torch, which the
launcher does not import (250 MB it would hold for the whole run): hence a process of its own.
"""

from __future__ import annotations

import sys
from pathlib import Path

from actors import journal
from deploy.supervise import BAD_INPUT_EXIT
from learner.files import RunFiles
from protocol.config import load_config
from protocol.records import FormatError


def check(config: Path, run_dir: Path, journal_dir: Path) -> None:
    """Raise :class:`~protocol.records.FormatError` for the first file of another format a role of the run
    configured by ``config`` would read in ``run_dir`` or, an actor's journal, in ``journal_dir``."""
    cfg = load_config(str(config))
    RunFiles.check_formats(cfg, run_dir)
    journal.check_formats(journal_dir, range(cfg.logical_actors))


def main(argv: list[str]) -> int:
    try:
        check(*(Path(arg) for arg in argv))
    except FormatError as exc:
        print(exc, file=sys.stderr)
        return BAD_INPUT_EXIT
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
