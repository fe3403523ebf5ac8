"""Helpers of the fault and security tests: run the CLI / driver as a subprocess in its own session, kill that
session (and the local Ray it started) by process id, find leaked processes, and list listening sockets."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable


def subprocess_env(**extra: str) -> dict:
    """The environment of a child CLI process: no Ray address to join, no usage stats, one torch thread."""
    env = dict(os.environ)
    env.pop("RAY_ADDRESS", None)
    env.update(RAY_USAGE_STATS_ENABLED="0", OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env.update(extra)
    return env


def start_cli(*args: str, env: dict | None = None, log_dir: Path | None = None) -> subprocess.Popen:
    """Start ``python -m orchestrator ARGS`` as the leader of a new session (its local Ray joins that session)."""
    # the child holds its own copies of the log files: the parent's are closed once it has started
    with contextlib.ExitStack() as logs:
        out, err = ([logs.enter_context(open(log_dir / name, "ab")) for name in ("stdout.txt", "stderr.txt")]
                    if log_dir else (subprocess.DEVNULL, subprocess.DEVNULL))
        return subprocess.Popen([PYTHON, "-m", "distillflow", *args], cwd=REPO, env=env or subprocess_env(),
                                stdout=out, stderr=err, start_new_session=True)


def short_temp_dir(prefix: str) -> str:
    """A short folder under /tmp (Ray's Unix socket paths must stay under 107 bytes)."""
    return tempfile.mkdtemp(prefix=prefix, dir="/tmp")


def session_pids(sid: int) -> list[int]:
    """Live processes whose session id is ``sid`` (the driver and every Ray process it started: Ray workers make
    their own process group, but stay in the driver's session)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            if os.getsid(int(entry)) == sid and not _is_zombie(int(entry)):
                out.append(int(entry))
        except (ProcessLookupError, PermissionError):
            continue
    return out


def _is_zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            return fh.read().rsplit(b")", 1)[1].split()[0] == b"Z"
    except OSError:
        return True


def processes_mentioning(text: str) -> list[int]:
    """Live processes whose command line contains ``text`` (e.g. a Ray temp dir given to one driver only)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                cmdline = fh.read().decode("utf-8", "replace")
        except OSError:
            continue
        if text in cmdline and not _is_zombie(int(entry)):
            out.append(int(entry))
    return out


def kill_session(sid: int, *, timeout: float = 20.0) -> list[int]:
    """SIGKILL every process of session ``sid`` by pid until none is left; returns the pids still alive after
    ``timeout`` (an empty list: nothing leaked)."""
    deadline = time.monotonic() + timeout
    while True:
        pids = session_pids(sid)
        if not pids or time.monotonic() > deadline:
            return pids
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        time.sleep(0.1)


def kill_cli(proc: subprocess.Popen, *, timeout: float = 20.0) -> list[int]:
    """SIGKILL a CLI started by :func:`start_cli` and its whole session; reap it; return leaked pids."""
    leaked = kill_session(proc.pid, timeout=timeout)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass
    return leaked


def wait_for(predicate: Callable[[], object], *, timeout: float, interval: float = 0.05,
             proc: subprocess.Popen | None = None, what: str = "condition"):
    """Poll ``predicate`` until it returns something truthy; AssertionError on timeout or if ``proc`` exits."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process exited (code {proc.returncode}) before {what}")
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(int(target[8:-1]))
    except OSError:
        pass
    return inodes


def _hex_ip(text: str) -> str:
    """Address of /proc/net/tcp{,6} (little-endian hex words) as a string; IPv4-mapped IPv6 as IPv4."""
    raw = bytes.fromhex(text)
    words = [raw[i:i + 4][::-1] for i in range(0, len(raw), 4)]
    addr = b"".join(words)
    if len(addr) == 4:
        return ".".join(str(b) for b in addr)
    if addr[:12] == b"\0" * 10 + b"\xff\xff":
        return ".".join(str(b) for b in addr[12:])
    if addr == b"\0" * 16:
        return "::"
    if addr == b"\0" * 15 + b"\1":
        return "::1"
    return addr.hex()


def listening_sockets(pids: list[int]) -> list[tuple[int, str, int]]:
    """``(pid, address, port)`` of every listening TCP socket the processes hold (Linux /proc)."""
    owner = {inode: pid for pid in pids for inode in _socket_inodes(pid)}
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[3] != "0A":  # TCP_LISTEN
                continue
            inode = int(cols[9])
            if inode in owner:
                ip, port = cols[1].split(":")
                out.append((owner[inode], _hex_ip(ip), int(port, 16)))
    return out
