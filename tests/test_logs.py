"""The daemon's logging: journald format when $JOURNAL_STREAM names stderr, else plain."""

from __future__ import annotations

import logging
import os
import re

import pytest

from cvfd import logs
from cvfd.logs import JOURNAL, PLAIN, setup_logging, syslog_priority


@pytest.fixture
def stream(tmp_path):
    """A real file (it has a fileno, a device and an inode, like journald's socket)."""
    f = open(tmp_path / "stderr.log", "w+", encoding="utf-8")
    yield f
    f.close()


@pytest.fixture(autouse=True)
def restore_logging():
    root = logging.getLogger()
    level = root.level
    noisy = {n: logging.getLogger(n).level for n in logs.NOISY_LOGGERS}
    yield
    for h in [h for h in root.handlers if isinstance(h, logs._CvfdHandler)]:
        root.removeHandler(h)
    root.setLevel(level)
    for n, lvl in noisy.items():
        logging.getLogger(n).setLevel(lvl)


def journal_env(f) -> dict[str, str]:
    st = os.fstat(f.fileno())
    return {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}


def written(f) -> list[str]:
    for h in logging.getLogger().handlers:
        h.flush()
    f.seek(0)
    return f.read().splitlines()


def test_journal_format_and_priorities(stream):
    assert setup_logging("DEBUG", stream=stream, environ=journal_env(stream)) == JOURNAL
    log = logging.getLogger("cvfd.daemon")
    log.debug("d")
    log.info("ready")
    log.warning("slow")
    log.error("failed")
    log.critical("estop")
    logging.getLogger("cvfd.bus.transport").log(25, "between info and warning")
    assert written(stream) == [
        "<7>cvfd.daemon: d",
        "<6>cvfd.daemon: ready",
        "<4>cvfd.daemon: slow",
        "<3>cvfd.daemon: failed",
        "<2>cvfd.daemon: estop",
        "<6>cvfd.bus.transport: between info and warning",
    ]


def test_priority_map():
    assert [syslog_priority(lvl) for lvl in (5, 10, 20, 25, 30, 40, 45, 50, 60)] == [7, 7, 6, 6, 4, 3, 3, 2, 2]


def test_journal_multiline_and_traceback_prefix_every_line(stream):
    setup_logging("INFO", stream=stream, environ=journal_env(stream))
    log = logging.getLogger("cvfd.daemon")
    log.warning("two\nlines\n")
    try:
        raise ValueError("bad slot")
    except ValueError:
        log.exception("task failed")
    lines = written(stream)
    assert lines[:2] == ["<4>cvfd.daemon: two", "<4>  lines"]
    assert lines[2] == "<3>cvfd.daemon: task failed"
    assert lines[3] == "<3>  Traceback (most recent call last):"
    assert lines[-1] == "<3>  ValueError: bad slot"
    assert all(line.startswith("<3>  ") for line in lines[3:])


def test_plain_format(stream):
    assert setup_logging("INFO", stream=stream, environ={}) == PLAIN
    logging.getLogger("cvfd.daemon").info("ready")
    logging.getLogger("cvfd.daemon").debug("not shown")
    (line,) = written(stream)
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} INFO cvfd\.daemon: ready", line), line


def test_journal_stream_of_another_file_falls_back_to_plain(stream, tmp_path):
    with open(tmp_path / "other", "w") as other:
        env = journal_env(other)  # e.g. inherited from a parent whose stderr was the journal
    assert setup_logging("INFO", stream=stream, environ=env) == PLAIN
    for junk in ("", "12", "a:b", "1:2:3"):
        assert setup_logging("INFO", stream=stream, environ={"JOURNAL_STREAM": junk}) == PLAIN
    logging.getLogger("x").warning("w")
    assert re.fullmatch(r"\S+ \S+ WARNING x: w", written(stream)[-1])


def test_stream_without_fileno_is_plain():
    import io

    buf = io.StringIO()
    assert setup_logging("INFO", stream=buf, environ={"JOURNAL_STREAM": "1:2"}) == PLAIN
    logging.getLogger("cvfd").info("hi")
    assert buf.getvalue().endswith("INFO cvfd: hi\n")


def test_idempotent_second_call_replaces_the_handler(stream, tmp_path):
    setup_logging("INFO", stream=stream, environ={})
    setup_logging("INFO", stream=stream, environ=journal_env(stream))
    ours = [h for h in logging.getLogger().handlers if isinstance(h, logs._CvfdHandler)]
    assert len(ours) == 1
    logging.getLogger("cvfd").info("once")
    assert written(stream) == ["<6>cvfd: once"]


def test_noisy_loggers_held_at_warning(stream):
    setup_logging("DEBUG", stream=stream, environ=journal_env(stream))
    logging.getLogger("zenoh").info("chatter")
    logging.getLogger("zenoh.net.runtime").debug("chatter")
    logging.getLogger("transitions.core").info("chatter")
    logging.getLogger("zenoh").warning("kept")
    assert written(stream) == ["<4>zenoh: kept"]
    setup_logging("ERROR", stream=stream, environ={})
    assert logging.getLogger("zenoh").level == logging.ERROR  # a stricter level wins


def test_bad_level():
    with pytest.raises(ValueError, match="log level"):
        setup_logging("LOUD", environ={})


def test_rate_limited_log_logs_a_burst_then_counts_per_interval(caplog):
    from cvfd.logs import RateLimitedLog

    now = [100.0]
    logger = logging.getLogger("cvfd.test.ratelimit")
    limited = RateLimitedLog(logger, burst=3, interval_s=10.0, clock=lambda: now[0])
    caplog.set_level(logging.INFO, logger="cvfd.test.ratelimit")
    for i in range(50):
        limited.log(logging.WARNING, "bad_value" if i % 2 else "not_json", "refused %d", i)
    assert [r.getMessage() for r in caplog.records] == ["refused 0", "refused 1", "refused 2"]
    limited.flush_due()  # the interval is not over: nothing yet
    assert len(caplog.records) == 3
    now[0] += 10.0
    limited.flush_due()
    summary = caplog.records[-1].getMessage()
    assert (
        summary.startswith("47 more like these not logged in the last 10 s")
        and "bad_value 24" in summary
        and "not_json 23" in summary
    ), summary
    limited.flush_due()  # counted once
    assert len(caplog.records) == 4
    limited.log(logging.WARNING, "x", "refused again")  # a new interval: in full
    assert caplog.records[-1].getMessage() == "refused again"


@pytest.mark.parametrize("kwargs", [{"burst": -1}, {"burst": 1.5}, {"interval_s": 0}])
def test_rate_limited_log_checks_its_options(kwargs):
    from cvfd.logs import RateLimitedLog

    with pytest.raises(ValueError):
        RateLimitedLog(logging.getLogger("x"), **kwargs)
