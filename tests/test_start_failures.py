"""Commands that cannot start say why in one line and exit 2, and at once: a port in use,
no hub where one is needed; the progress line on a terminal and in a file."""

from __future__ import annotations

import io
import socket
import subprocess
import time

import pytest
from helpers_proc import EXAMPLES, swarm_cmd

from swarm.launch.cli import main
from swarm.launch.report import ProgressLine, error_text
from swarm.net.ports import free_port, port_free, reachable

PAPER4 = str(EXAMPLES / "paper-4-robots.toml")


@pytest.fixture
def busy_port():
    """A port something listens on (a plain TCP socket: not a hub)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        yield int(s.getsockname()[1])
    finally:
        s.close()


def _one_line_exit_2(argv: list[str], timeout_s: float = 60.0) -> tuple[str, float]:
    t0 = time.monotonic()
    proc = subprocess.run(swarm_cmd(*argv), capture_output=True, text=True,
                          timeout=timeout_s, stdin=subprocess.DEVNULL)
    took = time.monotonic() - t0
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    return lines[0], took


def test_port_helpers(busy_port):
    assert not port_free(busy_port)
    assert reachable([f"tcp/127.0.0.1:{busy_port}"], 1.0)
    closed = free_port()
    assert port_free(closed)
    assert not reachable([f"tcp/127.0.0.1:{closed}"], 0.2)


def test_hub_on_a_port_in_use(busy_port):
    line, _ = _one_line_exit_2(["hub", "--port", str(busy_port), "-q"])
    assert "in use" in line and str(busy_port) in line


def test_launch_on_a_port_in_use(busy_port):
    line, took = _one_line_exit_2(["launch", PAPER4, "--port", str(busy_port), "--headless",
                                   "--no-record", "-q"])
    assert "in use" in line and str(busy_port) in line
    assert took < 30  # told before any child is started


@pytest.mark.parametrize("argv", [
    ["record", "{tmp}/x.mcap"],
    ["replay", "{fixture}"],
])
def test_no_hub_is_told_at_once(argv, tmp_path):
    port = free_port()
    fixture = str(tmp_path / "short.mcap")
    if "{fixture}" in argv:
        # (1 s is too short to converge: exit 1, and a log all the same)
        assert main(["sim", PAPER4, "--duration", "1", "--record", fixture, "-q"]) in (0, 1)
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{fixture}", fixture) for a in argv]
    line, took = _one_line_exit_2([*argv, "--connect", f"tcp/127.0.0.1:{port}", "-q"])
    assert "no hub" in line and str(port) in line
    assert took < 8  # not Zenoh's 10 s connect timeout


def test_bad_port_numbers():
    line, _ = _one_line_exit_2(["hub", "--port", "70000", "-q"])
    assert "0..65535" in line


def test_progress_line_in_a_file_is_plain_lines():
    out = io.StringIO()
    line = ProgressLine(out)
    assert not line.tty
    line.show("first")
    line.show("too soon")  # within a second of the first: not written
    line.show("forced", force=True)
    line.done()
    assert out.getvalue() == "first\nforced\n"


def test_progress_line_on_a_terminal_is_rewritten_in_place():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    line = ProgressLine(out)
    line.show("a long first line")
    line.show("short", force=True)
    line.done()
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")
    # the shorter line blanks what is left of the longer one
    assert text == "\ra long first line" + "\rshort" + " " * 12 + "\n"


def test_error_text_names_units():
    txt = error_text([0.1, -0.2, 0.05, 1.5, -2.0])
    assert txt.startswith("error mu1 +0.100 m")
    assert "theta +0.050 rad" in txt and "s2 -2.000 m2" in txt


def test_two_runs_in_one_second_get_their_own_log_and_folder(tmp_path, monkeypatch):
    import swarm.launch.recording as rec
    from swarm.launch.recording import launch_record_path, run_folder

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rec.time, "strftime", lambda _fmt: "20261215-120000")  # one second
    logs = [launch_record_path(None, False, "s") for _ in range(3)]
    folders = [run_folder(None, "s") for _ in range(3)]
    assert len(set(logs)) == 3 and all((tmp_path / p).is_file() for p in logs)
    assert len(set(folders)) == 3 and all(f.is_dir() for f in folders)
    assert logs[1].endswith("-2.mcap") and str(folders[2]).endswith("-3")
