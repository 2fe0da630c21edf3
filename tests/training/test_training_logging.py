"""The training loop's messages: stdlib logging for API users (silenced or routed like any logger), and train.py's
terminal lines (INFO on stdout, warnings on stderr, each once)."""

import json
import logging
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import load_train_py

from topicfm_jax.training import loop

REPO = Path(__file__).resolve().parents[2]


def _report():
    """loop.report on a source whose reader failed on two photos: one warning, then the JSON line (INFO)."""
    data = loop.Data(SimpleNamespace(reader=SimpleNamespace(read_failures={"b.jpg", "a.jpg"})), None, None)
    loop.report(data, loop.Progress(state=None, step=7, metrics={"loss": 0.5}))


def test_loop_messages_go_through_logging(caplog, capsys):
    caplog.set_level(logging.INFO, logger="topicfm_jax")
    _report()
    got = [(r.name, r.levelno, r.getMessage()) for r in caplog.records]
    assert got == [("topicfm_jax.training.loop", logging.WARNING,
                    "warning: skipped 2 photo(s) that failed to decode: a.jpg, b.jpg"),
                   ("topicfm_jax.training.loop", logging.INFO, json.dumps({"step": 7, "loss": 0.5}))]
    assert capsys.readouterr().out == ""  # nothing printed by the library itself


def test_an_api_user_silences_the_loop(caplog, capsys):
    caplog.set_level(logging.INFO)  # pytest's handler listens from INFO up ...
    logger = logging.getLogger("topicfm_jax.training")
    old = logger.level
    logger.setLevel(logging.ERROR)  # ... but the user keeps only the errors of training
    try:
        _report()
    finally:
        logger.setLevel(old)
    assert [r for r in caplog.records if r.name.startswith("topicfm_jax")] == []
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""


def test_an_api_user_routes_the_loop_messages_to_a_handler_of_their_own():
    records = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    logger = logging.getLogger("topicfm_jax.training.loop")
    handler, old = Keep(), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        _report()
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old)
    assert records[-1] == json.dumps({"step": 7, "loss": 0.5}) and "a.jpg, b.jpg" in records[0]


@pytest.fixture
def train_py():
    """train.py as a module, loaded from its path (no sys.path edit)."""
    return load_train_py()


def test_train_py_prints_the_messages_as_lines(train_py, capsys):
    """INFO on stdout, warnings and errors on stderr, the message alone and once (Orbax's import gives the root
    logger a handler, absl's basicConfig: the records do not reach it); the logger is as it was afterwards."""
    root = logging.StreamHandler(sys.stderr)  # a root handler as absl's, on this test's stderr
    root.setFormatter(logging.Formatter(logging.BASIC_FORMAT))
    logging.getLogger().addHandler(root)
    logger = logging.getLogger("topicfm_jax")
    before = (logger.level, logger.propagate, list(logger.handlers))
    try:
        with train_py.terminal_messages():
            _report()
            try:
                raise RuntimeError("boom")
            except RuntimeError:
                loop.logger.error("train.py: unexpected error at step 7", exc_info=True)
    finally:
        logging.getLogger().removeHandler(root)
    cap = capsys.readouterr()
    assert cap.out == json.dumps({"step": 7, "loss": 0.5}) + "\n"
    err = cap.err.splitlines()
    assert err[0] == "warning: skipped 2 photo(s) that failed to decode: a.jpg, b.jpg"
    assert err[1] == "train.py: unexpected error at step 7" and err[2].startswith("Traceback")
    assert err[-1] == "RuntimeError: boom" and err.count("RuntimeError: boom") == 1  # once: not also via root
    assert (logger.level, logger.propagate, list(logger.handlers)) == before
    _report()  # outside train.py's main: not on stdout
    assert capsys.readouterr().out == ""
