"""The check ``udwer run --resume`` runs before it starts any role: every file the roles would read at start
is of the current format, read with the roles' own readers (``deploy/formats.py``); a fresh run's, of the
guidance datasets it is given (``deploy.launcher.guidance_refusal``)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
from old_files import OLD, run_dir_with_an_old
from test_guidance_data import chunk

from deploy import launcher, simulate
from deploy.formats import check, main
from deploy.supervise import BAD_INPUT_EXIT
from learner.durable import CHECKPOINT_FORMAT
from learner.guidance_data import GuidanceWriter
from protocol.config import load_config
from protocol.records import FormatError

FIELD = {"checkpoint": rf"field 'format_version' missing .*expected format_version {CHECKPOINT_FORMAT}",
         "chunk log": r"field 'format' missing .*expected format 'udwer chunk log'",
         "journal": r"field 'format' missing .*expected format 'udwer actor journal'",
         "guidance dataset": r"field 'format' missing .*expected format 'udwer guidance dataset'"}


def args(run_dir) -> list:
    return [run_dir / "config.json", run_dir, run_dir / "journal"]


@pytest.mark.parametrize("old", OLD)
def test_a_file_from_before_the_formats_is_refused_naming_it_the_field_and_the_version_expected(tmp_path, old):
    path = run_dir_with_an_old(old, tmp_path / "run")
    before = sorted((p.name, p.stat().st_size) for p in (tmp_path / "run").rglob("*"))
    with pytest.raises(FormatError, match=FIELD[old]) as err:
        check(*args(tmp_path / "run"))
    assert str(err.value).startswith(f"{path}: ")
    assert sorted((p.name, p.stat().st_size) for p in (tmp_path / "run").rglob("*")) == before


def test_a_run_of_the_current_formats_passes_and_so_does_a_run_with_nothing_to_resume(tmp_path):
    run_dir_with_an_old(None, tmp_path / "run")
    check(*args(tmp_path / "run"))
    (tmp_path / "empty").mkdir()
    (tmp_path / "run" / "config.json").rename(tmp_path / "empty" / "config.json")
    check(*args(tmp_path / "empty"))


def test_a_corrupt_newest_checkpoint_is_passed_over_as_the_learner_passes_it_and_left_where_it_is(tmp_path):
    """The learner falls back to the previous checkpoint: the check reads that one, and renames nothing."""
    old = run_dir_with_an_old("checkpoint", tmp_path / "run")
    newest = old.with_name("state-000002.ckpt")
    newest.write_bytes(b"cut off")
    with pytest.raises(FormatError, match=FIELD["checkpoint"]) as err:
        check(*args(tmp_path / "run"))
    assert str(err.value).startswith(f"{old}: ") and newest.read_bytes() == b"cut off"


def test_the_check_s_process_prints_the_error_and_exits_with_the_code_the_launcher_does_not_restart(tmp_path, capsys):
    path = run_dir_with_an_old("journal", tmp_path / "run")
    assert main([str(a) for a in args(tmp_path / "run")]) == BAD_INPUT_EXIT
    assert capsys.readouterr().err.startswith(f"{path}: field 'format' missing")
    run_dir_with_an_old(None, tmp_path / "good")
    assert main([str(a) for a in args(tmp_path / "good")]) == 0


def given(*datasets) -> list[str]:
    return [f"run.guidance={json.dumps([str(path) for path in datasets])}"]


def current_dataset(tmp_path) -> Path:
    """A guidance dataset this udwer wrote: one chunk's expert row."""
    writer = GuidanceWriter(tmp_path / "current.msgpack")
    writer.add(chunk(0, ["agent", "human"]))
    writer.close()
    return writer.path


BUSES = {"zenoh": lambda cfg, run_dir: launcher.run(cfg, "fresh", run_dir, launcher.free_endpoint(), progress=False),
         "memory": lambda cfg, run_dir: simulate.run(cfg, "fresh", run_dir)}


@pytest.mark.parametrize("bus", BUSES)
def test_a_fresh_run_given_an_old_guidance_dataset_is_refused_before_it_makes_its_run_directory(tmp_path, caplog, bus):
    """Exit 2 with one error naming the file and the field, nothing started, no run directory to clear away,
    on either bus (before: every role started and the learner exited 65 on it)."""
    old = run_dir_with_an_old("guidance dataset", tmp_path / "old")
    current = current_dataset(tmp_path)
    cfg = load_config(None, given(current, old))
    assert BUSES[bus](cfg, tmp_path / "fresh") == 2
    assert not (tmp_path / "fresh").exists()
    (error,) = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert error.startswith(f"cannot start a run in {tmp_path / 'fresh'}: {old}: field 'format' missing")
    assert "no role started" in error and "expected format 'udwer guidance dataset'" in error


def test_the_guidance_datasets_of_this_udwer_pass_the_fresh_run_s_check_and_a_corrupt_one_does_not(tmp_path):
    current = current_dataset(tmp_path)
    assert launcher.guidance_refusal(load_config(None, given(current))) is None
    assert launcher.guidance_refusal(load_config(None, [])) is None
    (tmp_path / "cut.msgpack").write_bytes(b"cut off")
    refused = launcher.guidance_refusal(load_config(None, given(tmp_path / "cut.msgpack")))
    assert refused is not None and str(tmp_path / "cut.msgpack") in refused
