#!/usr/bin/env python3
"""Runs a command on a pseudo-terminal, as a person at a terminal would, and answers its question.

The command's stdin, stdout and stderr are the pty's slave side, `--columns` wide, so it sees a
terminal (`vrwcal run --write ask` asks only there, and draws its status line only there). The
first time its output matches `--expect` (a regular expression), `--answer` and a newline are
typed. Once the file `--stop-when-exists` appears (a simulated vehicle's truth record, written
when its flight ends), the command gets SIGINT, as from Ctrl-C. Everything it printed goes to
`--transcript`; the exit code is the command's (or 124 after `--timeout` wall seconds, a hang
guard only).

Standard library only (pty, select, fcntl, termios), so it runs wherever the tests run.

    python3 sitl/pty_run.py --expect 'write EK3_ACC_P_NSE = ' --answer y \\
        --stop-when-exists truth.json --transcript out.txt -- vrwcal run --write ask ...
"""

import argparse
import fcntl
import os
import pty
import re
import select
import signal
import struct
import sys
import termios
import time


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--expect", required=True, help="regular expression of the question")
    p.add_argument("--answer", required=True, help="what to type (a newline follows)")
    p.add_argument("--stop-when-exists", help="SIGINT the command once this file exists")
    p.add_argument("--transcript", required=True, help="everything the command printed")
    p.add_argument("--columns", type=int, default=100, help="terminal width")
    p.add_argument("--timeout", type=float, default=600.0, help="wall-clock hang guard (s)")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command")
    a = p.parse_args(argv)
    if a.command and a.command[0] == "--":
        a.command = a.command[1:]
    if not a.command:
        p.error("give the command after --")
    return a


def main(argv):
    a = parse_args(argv)
    pid, fd = pty.fork()
    if pid == 0:
        os.execvp(a.command[0], a.command)
    fcntl.ioctl(fd, termios.TIOCSWINSZ, struct.pack("HHHH", 40, a.columns, 0, 0))
    os.kill(pid, signal.SIGWINCH)
    out = bytearray()
    answered = False
    interrupted = False
    expect = re.compile(a.expect.encode())
    deadline = time.monotonic() + a.timeout
    status = None
    while status is None:
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            status = 124 << 8
            break
        readable, _, _ = select.select([fd], [], [], 0.1)
        if readable:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # EIO: the slave side closed (the command exited)
                chunk = b""
            out += chunk
        if not answered and expect.search(out):
            os.write(fd, a.answer.encode() + b"\n")
            answered = True
        if not interrupted and a.stop_when_exists and os.path.exists(a.stop_when_exists):
            os.kill(pid, signal.SIGINT)
            interrupted = True
        done, st = os.waitpid(pid, os.WNOHANG)
        if done:
            # Drain what is left on the master side.
            while True:
                try:
                    r, _, _ = select.select([fd], [], [], 0.1)
                    if not r:
                        break
                    chunk = os.read(fd, 65536)
                    if not chunk:
                        break
                    out += chunk
                except OSError:
                    break
            status = st
    with open(a.transcript, "wb") as f:
        f.write(bytes(out))
    if os.WIFEXITED(status):
        return os.WEXITSTATUS(status)
    return 128 + os.WTERMSIG(status)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
