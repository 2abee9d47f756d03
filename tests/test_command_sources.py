"""Command sources: timed scripts, JSON lines on stdin and on a Unix socket, and `hexbot run`'s options for them."""

from __future__ import annotations

import grp
import json
import math
import os
import random
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import pytest
from fuzzing import KEYS, random_line
from process_helpers import after_robot_line, assert_one_line_error
from waiting import read_line, wait_until

from hexbot.cli import build_parser, main
from hexbot.cli.run import command_source
from hexbot.command import COMMAND_FIELDS, STAND, Command, CommandError, CommandLimits
from hexbot.command.sources import Script, ScriptError
from hexbot.command.stream import (MAX_LINE, MAX_TIMEOUT, Lines, SocketStream, StdinStream, StreamSource, may_drive,
                                   read_message, socket_group)
from hexbot.errors import HexbotError

HEXBOT = [sys.executable, "-m", "hexbot"]

# A hexagon of feet 0.2 m from the centre: walks up to 0.15 m/s, turns up to 0.75 rad/s on the spot.
FEET = tuple((0.2 * math.cos(a), 0.2 * math.sin(a)) for a in [math.pi / 6 + k * math.pi / 3 for k in range(6)])
LIMITS = CommandLimits.uniform(0.15, FEET, height=(-0.02, 0.02), tilt=0.14)


def within(command: Command) -> bool:
    return LIMITS.clip(command)[0] == command and not LIMITS.clip(command)[1]


def hexbot(*args, **kwargs):
    return subprocess.run([*HEXBOT, *args], capture_output=True, text=True, timeout=120, **kwargs)


def test_a_command_holds_floats_whatever_numbers_it_was_given_and_refuses_the_rest():
    import numpy as np

    command = Command(vx=1, vy=np.float32(0.5), wz=np.int64(-2), height=0.01)
    assert all(type(getattr(command, name)) is float for name in COMMAND_FIELDS)
    assert (command.vx, command.vy, command.wz, command.height) == (1.0, 0.5, -2.0, 0.01)
    for bad in (True, "0.1", None, math.inf, -math.inf, math.nan, np.float64("nan"), np.float32("inf")):
        with pytest.raises(CommandError, match="command vx must be a finite number"):
            Command(vx=bad)


# --- timed scripts ---------------------------------------------------------------------------

SCRIPT = """\
# forward, then a turn on the spot
[[step]]
vx = 0.1
seconds = 2

[[step]]
wz = 0.3
height = -0.01
seconds = 1.5
"""


def test_a_script_walks_its_steps_in_order_then_stands(tmp_path):
    path = tmp_path / "walk.toml"
    path.write_text(SCRIPT)
    script = Script.load(path)
    assert script.duration == 3.5
    assert script.command(0.0) == Command(vx=0.1)
    assert script.command(1.999) == Command(vx=0.1)
    assert script.command(2.0) == Command(wz=0.3, height=-0.01)  # a step owns its start, not its end
    assert script.command(3.49) == Command(wz=0.3, height=-0.01)
    assert script.command(3.5) == STAND
    assert script.command(100.0) == STAND


def test_a_step_beyond_the_limits_is_clipped_and_said_once_naming_the_step(tmp_path):
    path = tmp_path / "fast.toml"
    path.write_text("[[step]]\nvx = 0.05\nseconds = 1\n[[step]]\nvx = 0.6\nroll = 0.5\nseconds = 1\n")
    script, said = Script.load(path).within(LIMITS)
    assert script.command(0.5) == Command(vx=0.05)
    assert script.command(1.5) == Command(vx=LIMITS.max_speed, roll=LIMITS.tilt)
    assert len(said) == 2 and all(f"{path} step 2" in sentence for sentence in said)
    assert "roll" in said[0] and "scaled" in said[1]  # the pose first: a posed body may walk slower


@pytest.mark.parametrize("text, where", [
    ("[[step]]\nvx = 0.1\nseconds = \n", "line 3"),  # TOML's own error names the line
    ("[[step]]\nvx = 0.1\nseconds = 1\n[[step]]\nvz = 0.1\nseconds = 1\n", "step 2: unknown key 'vz'"),
    ("[[step]]\nvx = 0.1\n", "step 1: give its length"),
    ("[[step]]\nvx = 0.1\nseconds = -1\n", "step 1: seconds must be a positive number"),
    ("[[step]]\nvx = 0.1\nseconds = inf\n", "step 1: seconds must be a positive number"),
    ("[[step]]\nvx = true\nseconds = 1\n", "step 1: command vx must be a finite number"),
    ("[[step]]\nvx = 'fast'\nseconds = 1\n", "step 1: command vx must be a finite number"),
    ("[[step]]\nvx = nan\nseconds = 1\n", "step 1: command vx must be a finite number"),
    ("", "no steps"),
    ("step = 3\n", "no steps"),
    ("[walk]\nvx = 1\n", "unknown table or key 'walk'"),
    ("step = [1]\n", "step 1: not a table"),
])
def test_a_malformed_script_is_one_line_naming_the_file_and_where(tmp_path, text, where):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScriptError) as error:
        Script.load(path)
    message = str(error.value)
    assert str(path) in message and where in message and "\n" not in message


def test_a_missing_script_is_a_one_line_error(tmp_path):
    with pytest.raises(HexbotError, match="cannot read it"):
        Script.load(tmp_path / "nothing.toml")


# --- messages --------------------------------------------------------------------------------

def test_an_accepted_message_is_a_whole_command_and_its_reply_says_it():
    reply = read_message(b'{"vx": 0.1, "wz": -0.2}', LIMITS)
    assert reply.ok and reply.command == Command(vx=0.1, wz=-0.2)  # the fields left out are 0
    assert json.loads(reply.line()) == {"ok": True, "command": {"vx": 0.1, "vy": 0.0, "wz": -0.2, "height": 0.0,
                                                                "roll": 0.0, "pitch": 0.0}}
    assert read_message(b"{}", LIMITS).command == STAND


REFUSALS = [
    (b"vx=0.1", "not JSON"),
    (b'{"vx": 0.1', "not JSON"),
    (b"\xff\xfe{}", "not UTF-8"),
    (b"[0.1, 0, 0]", "not a JSON object but an array"),
    (b'"vx"', "not a JSON object but a string"),
    (b"0.1", "not a JSON object but a number"),
    (b"null", "not a JSON object but null"),
    (b'{"speed": 0.1}', "unknown key 'speed'"),
    (b'{"vx": 0.1, "vx": 0.2}', "key 'vx' given twice"),
    (b'{"vx": "0.1"}', "vx must be a number, got a string"),
    (b'{"vx": true}', "vx must be a number, got a boolean"),
    (b'{"vx": null}', "vx must be a number, got null"),
    (b'{"vx": {"value": 0.1}}', "vx must be a number, got an object"),
    (b'{"vx": [0.1]}', "vx must be a number, got an array"),
    (b'{"vx": NaN}', "NaN is not a finite number"),
    (b'{"wz": -Infinity}', "-Infinity is not a finite number"),
    (b'{"vx": 1e999}', "vx is not a finite number"),
    (b'{"vx": ' + b"9" * 400 + b"}", "vx is too large"),
    (b"[" * 2000 + b"]" * 2000, "not JSON"),
    (b'{"vx": 0.5}', "out of range: vx +0.500 m/s, vy +0.000 m/s, wz +0.00 rad/s is 3.33 times what the legs can follow (forward up to 0.150 m/s"),
    (b'{"wz": 2}', "out of range"),
    (b'{"height": 0.05}', "out of range: height +50 mm is outside [-20, +20] mm"),
    (b'{"pitch": -0.3}', "out of range: pitch -17.2 deg is beyond"),
    (b'{"vx": 0.0}' + b" " * MAX_LINE, "line longer than 4096 bytes"),
]


@pytest.mark.parametrize("line, reason", REFUSALS, ids=[reason[:40] for _, reason in REFUSALS])
def test_a_message_that_is_not_one_or_asks_too_much_is_refused_with_its_reason(line, reason):
    reply = read_message(line, LIMITS)
    assert not reply.ok and reason in reply.error
    assert json.loads(reply.line()) == {"ok": False, "error": reply.error}


def test_a_refused_message_changes_nothing():
    source = StreamSource(LIMITS, "test", clock=lambda: 0.0)
    source.handle(b'{"vx": 0.1}')
    for line in (b"garbage", b'{"vx": 5}', b'{"vx": NaN}', None):
        assert not source.handle(line).ok
    assert source.command(0.0) == Command(vx=0.1)
    assert (source.accepted, source.refused) == (1, 4)


def test_blank_lines_are_not_messages():
    source = StreamSource(LIMITS, "test")
    assert source.handle(b"") is None and source.handle(b"  \r") is None


def test_a_line_over_the_limit_is_cut_off_at_once_and_the_next_line_is_read():
    lines = Lines()
    assert lines.feed(b'{"vx"') == []
    assert lines.feed(b"x" * MAX_LINE) == [None]  # said as soon as it is too long, not at its end
    assert lines.feed(b"y" * 100_000) == []  # the rest of it is dropped, not held
    assert lines.feed(b'\n{"vx": 0.1}\n{"vy"') == [b'{"vx": 0.1}']
    assert lines.feed(b": 0.1}\n") == [b'{"vy": 0.1}']
    assert lines.feed(b"a" * MAX_LINE + b"\n") == [b"a" * MAX_LINE]  # exactly the limit is a line


# --- the fuzz ----------------------------------------------------------------------------------

def test_fuzz_no_message_raises_or_leaves_a_command_beyond_the_limits():
    rng = random.Random(20261220)
    now = [0.0]
    source = StreamSource(LIMITS, "fuzz", timeout=1e9, clock=lambda: now[0])
    tried = accepted = 0
    for _ in range(6000):
        line = random_line(rng)
        # Fed as a byte stream in random pieces, as a pipe or a socket delivers it.
        stream = line + b"\n"
        lines, feeder = [], Lines()
        while stream:
            cut = rng.randrange(1, len(stream) + 1)
            lines += feeder.feed(stream[:cut])
            stream = stream[cut:]
        for piece in lines:
            reply = source.handle(piece)
            tried += 1
            if reply is None:
                continue
            json.loads(reply.line())  # every reply is one valid JSON line
            assert "\n" not in reply.line()
            if reply.ok:
                accepted += 1
                assert within(reply.command), line[:200]
            command = source.command(0.0)
            assert within(command) and all(math.isfinite(getattr(command, key)) for key in KEYS)
    print(f"fuzz: {tried} messages tried, {accepted} accepted, {source.refused} refused")
    assert tried >= 6000 and accepted > 100 and source.refused > 3000  # both sides exercised


def test_fuzz_the_stdin_reader_survives_any_byte_stream():
    # Random lines and raw bytes (newlines among them) through a real pipe, in pieces of any size;
    # then one good message, which the reader must still take.
    rng = random.Random(7)
    input_read, input_write = os.pipe()
    sink = os.open(os.devnull, os.O_WRONLY)
    sent = 0
    try:
        with StdinStream(LIMITS, timeout=1e9, input_fd=input_read, output_fd=sink) as source:
            for _ in range(1500):
                piece = random_line(rng) + b"\n" if rng.random() < 0.7 else bytes(
                    rng.randrange(256) for _ in range(rng.randrange(1, 3000)))
                os.write(input_write, piece)
                sent += 1
                assert within(source.command(0.0))
            os.write(input_write, b'\n{"vx": 0.0123}\n')
            wait_until(lambda: source.command(0.0) == Command(vx=0.0123), "the good message after the fuzz")
            print(f"stream fuzz: {sent} pieces written, {source.accepted} accepted, {source.refused} refused")
            assert source.accepted + source.refused >= 1000
    finally:
        os.close(input_read)
        os.close(input_write)
        os.close(sink)


# --- silence -----------------------------------------------------------------------------------

def test_a_silent_source_stands_after_the_timeout_says_so_once_and_resumes_on_the_next_message():
    now = [100.0]
    said = []
    source = StreamSource(LIMITS, "stdin", timeout=0.5, warn=said.append, clock=lambda: now[0])
    assert source.command(0.0) == STAND  # nothing heard yet: standing, and nothing to say
    now[0] += 10.0
    assert source.command(0.0) == STAND and said == []
    source.handle(b'{"vx": 0.1, "height": 0.01}')
    now[0] += 0.5
    assert source.command(0.0) == Command(vx=0.1, height=0.01)  # 0.5 s is not longer than the timeout
    now[0] += 0.01
    assert source.command(0.0) == STAND  # the pose offsets too
    assert source.command(0.02) == STAND
    assert said == ["no command from stdin for 0.5 s: standing still until the next one"]
    source.handle(b"garbage")  # a refused message is not talking
    assert source.command(0.04) == STAND
    source.handle(b'{"wz": 0.2}')
    assert source.command(0.06) == Command(wz=0.2)
    now[0] += 1.0
    assert source.command(0.08) == STAND and len(said) == 2  # a new silence is said again


# --- channels ------------------------------------------------------------------------------------

def test_stdin_stream_replies_to_each_message_on_its_output():
    input_read, input_write = os.pipe()
    output_read, output_write = os.pipe()
    replies = os.fdopen(output_read, "rb", buffering=0)
    try:
        with StdinStream(LIMITS, input_fd=input_read, output_fd=output_write) as source:
            os.write(input_write, b'{"vx": 0.1}\n\nnot json\n{"vy": ')
            assert json.loads(read_line(replies, "the first reply"))["ok"] is True
            assert "not JSON" in json.loads(read_line(replies, "the second reply"))["error"]
            os.write(input_write, b"0.05}\n")
            assert json.loads(read_line(replies, "the third reply"))["command"]["vy"] == 0.05
            assert source.command(0.0) == Command(vy=0.05)
            os.close(input_write)  # the end of the input: the source goes on answering with the last command
            input_write = None
            assert source.command(0.0) == Command(vy=0.05)
    finally:
        for fd in (input_read, input_write, output_write):
            if fd is not None:
                os.close(fd)
        replies.close()


def connect(path) -> socket.socket:
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.settimeout(20.0)
    client.connect(str(path))
    return client


def test_socket_is_the_owners_alone_and_answers_on_the_same_connection(tmp_path):
    path = tmp_path / "drive.sock"
    # A timeout far longer than the test, so that the first client stays on, silent or not.
    with SocketStream(LIMITS, path, timeout=60.0) as source:
        assert stat.S_ISSOCK(os.stat(path).st_mode)
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        client = connect(path)
        replies = client.makefile("rb")
        client.sendall(b'{"vx": 0.05}\n{"vx": 9}\n')
        assert json.loads(replies.readline())["ok"] is True
        refused = json.loads(replies.readline())
        assert refused["ok"] is False and "out of range" in refused["error"]
        assert source.command(0.0) == Command(vx=0.05)
        # One client drives at a time: a second one is told so on its own connection.
        other = connect(path)
        assert "another client is driving" in json.loads(other.makefile("rb").readline())["error"]
        other.close()
        replies.close()
        client.close()
        # Once the first has gone, another may drive at once.
        third = connect(path)
        third.sendall(b'{"wz": 0.1}\n')
        assert json.loads(third.makefile("rb").readline())["ok"] is True
        assert source.command(0.0) == Command(wz=0.1)
        third.close()
    assert not path.exists()  # removed at exit


def test_socket_never_replaces_a_file_or_a_live_socket_but_replaces_a_stale_one(tmp_path):
    regular = tmp_path / "notes.txt"
    regular.write_text("keep me")
    with pytest.raises(HexbotError, match="exists and is not a socket"):
        SocketStream(LIMITS, regular).__enter__()
    assert regular.read_text() == "keep me"
    path = tmp_path / "live.sock"
    with SocketStream(LIMITS, path):
        with pytest.raises(HexbotError, match="another program is listening there"):
            SocketStream(LIMITS, path).__enter__()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))  # bound, never listening, closed: what a killed program leaves behind
    stale.close()
    with SocketStream(LIMITS, path):
        connect(path).close()
    assert not path.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]  # no staging directory left over


# --- the timeout's bound ----------------------------------------------------------------------

def refusal(argv: list[str], capsys) -> str:
    """The one line `hexbot` refuses `argv` with (exit 2, no traceback), run in this process."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse refuses by exiting
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    lines = after_robot_line(err)
    assert len(lines) == 1, err
    return lines[0]


def test_run_bounds_the_command_timeout(tmp_path, capsys):
    path = str(tmp_path / "drive.sock")
    assert f"at most {MAX_TIMEOUT:g} s, got 5.01" in refusal(["run", "--listen", path, "--command-timeout", "5.01"],
                                                             capsys)
    assert "at most" in refusal(["run", "--stdin", "--command-timeout", "inf"], capsys)
    assert "must be positive" in refusal(["run", "--stdin", "--command-timeout", "0"], capsys)
    assert build_parser().parse_args(["run", "--stdin", "--command-timeout", "5"]).command_timeout == MAX_TIMEOUT


# --- the socket's mode and group --------------------------------------------------------------

NOBODY = 65534
"""uid and gid of the user nobody: a user other than hexbot's, for the tests that run as root."""

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root: it forks children that become the user "
                                "nobody (uid 65534)")


def group_name(gid: int) -> str:
    return grp.getgrgid(gid).gr_name


def another_group() -> str:
    """A group other than this process's own that it may give a socket file to: one of its
    supplementary groups, or as root any (root may give a file to any group)."""
    ours = [gid for gid in os.getgroups() if gid != os.getegid()]
    if not ours and os.geteuid() == 0:
        ours = [group.gr_gid for group in grp.getgrall() if group.gr_gid not in (os.getegid(), NOBODY)]
    if not ours:
        pytest.skip("this user is in no group but its own, so the socket's group cannot be seen to change")
    return group_name(ours[0])


class Nobody:
    """A child forked as the user nobody, with group `gid` and supplementary `groups`, that calls
    `act` once `run` tells it to and hands back the line `act` returns.

    Forked at once, before the test starts any thread; `act` runs in the child, so it may only
    hand back what it found, as text.
    """

    def __init__(self, act: Callable[[], str], gid: int, groups: list[int]):
        go_read, self._go = os.pipe()
        out_read, out_write = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:
            os.close(self._go)
            os.close(out_read)
            self._child(act, gid, groups, go_read, out_write)
        os.close(go_read)
        os.close(out_write)
        self._out = os.fdopen(out_read, "rb", buffering=0)

    @staticmethod
    def _child(act, gid: int, groups: list[int], go: int, out: int) -> None:
        try:
            try:
                os.setgroups(groups)  # the groups first: once nobody, it may change none
                os.setgid(gid)
                os.setuid(NOBODY)
                os.read(go, 1)
                line = act()
            except BaseException as e:
                line = f"the child failed: {e!r}"
            os.write(out, (line.replace("\n", " ") + "\n").encode())
        finally:
            os._exit(0)  # never back into pytest

    def run(self) -> str:
        """Let it act; the line it hands back."""
        try:
            os.write(self._go, b"x")
            return read_line(self._out, "the line of the child run as nobody")
        finally:
            os.kill(self.pid, signal.SIGKILL)  # gone already unless it hangs
            os.waitpid(self.pid, 0)
            os.close(self._go)
            self._out.close()


def test_run_refuses_a_socket_mode_others_may_write_or_the_group_without_a_name(tmp_path, capsys):
    path = str(tmp_path / "drive.sock")
    for mode in ("666", "602", "622", "0o606"):
        assert "would let every local user drive the robot" in refusal(["run", "--listen", path, "--listen-mode",
                                                                         mode], capsys)
    assert "name that group with --listen-group NAME" in refusal(["run", "--listen", path, "--listen-mode", "660"],
                                                                 capsys)
    assert "would let every local user" in refusal(["run", "--listen", path, "--listen-mode", "666",
                                                    "--listen-group", group_name(os.getegid())], capsys)
    assert "--listen-group no-such-group-here: no such group" in refusal(
        ["run", "--listen", path, "--listen-mode", "660", "--listen-group", "no-such-group-here"], capsys)
    assert "give --listen PATH" in refusal(["run", "--listen-group", group_name(os.getegid())], capsys)
    with pytest.raises(HexbotError, match="would let every local user"):  # the library refuses it too
        SocketStream(LIMITS, tmp_path / "s", mode=0o666)
    assert not os.path.lexists(path)


def test_run_gives_the_socket_to_the_named_group_with_its_mode(tmp_path):
    path = tmp_path / "group.sock"
    name = another_group()
    args = build_parser().parse_args(["run", "--listen", str(path), "--listen-mode", "660", "--listen-group", name])
    factory, _ = command_source(args)
    with factory(SimpleNamespace(limits=LIMITS)):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o660
        assert group_name(os.stat(path).st_gid) == name != group_name(os.getegid())
    assert not path.exists()


@needs_root
def test_a_user_may_name_only_a_group_it_is_in():
    joined = next(group for group in grp.getgrall() if group.gr_gid not in (0, NOBODY)
                  and "nobody" not in group.gr_mem)

    def name_groups() -> str:
        own = socket_group(joined.gr_name).gid
        try:
            socket_group(group_name(0))
        except HexbotError as e:
            return f"{own} | {e}"
        return f"{own} | root's group accepted"

    line = Nobody(name_groups, NOBODY, [joined.gr_gid]).run()
    assert line == f"{joined.gr_gid} | --listen-group {group_name(0)}: this user is not in that group, so cannot " \
                   "give the socket to it; name one of your groups (see `id`)"


# --- who connects -----------------------------------------------------------------------------

@pytest.fixture
def shared_dir():
    """A directory every user may reach a socket in (tmp_path is its owner's alone)."""
    path = Path(tempfile.mkdtemp(prefix="hexbot-test-", dir="/tmp"))  # not $TMPDIR, which may be private
    path.chmod(0o711)
    yield path
    shutil.rmtree(path)


def ask(path: Path, message: bytes = b"") -> Callable[[], str]:
    """A client's act: connect to `path`, send `message` if any, and return the first line answered."""
    def act() -> str:
        client = connect(path)
        try:
            client.sendall(message)
        except BrokenPipeError:
            pass  # a refused client: the answer came and the socket closed before it spoke; the answer is still there
        return client.makefile("rb").readline().decode()
    return act


def test_the_socket_admits_its_own_user_root_and_the_named_group_only():
    owner, group = 1000, 27
    assert may_drive(owner, [], owner, None) and may_drive(0, [], owner, None)
    assert not may_drive(1001, [owner, 27], owner, None)  # without a named group, no one else at all
    assert may_drive(1001, [100, 27], owner, group)  # the group among its own
    assert not may_drive(1001, [100, 1000], owner, group)


@needs_root
def test_a_client_of_another_user_is_refused_and_said_while_the_driver_drives_on(shared_dir):
    path = shared_dir / "drive.sock"
    ours = os.getegid()
    if ours in os.getgrouplist("nobody", NOBODY):
        pytest.skip(f"the group database lists nobody in group {group_name(ours)}, whom the test needs it outside of")
    # The child holds the socket's group only as a supplementary group it was given, which the group
    # database does not list for nobody: the file's mode lets it connect, the peer check must not.
    stranger = Nobody(ask(path), NOBODY, [ours])
    said: list[str] = []
    with SocketStream(LIMITS, path, mode=0o660, timeout=60.0, warn=said.append,
                      group=socket_group(group_name(ours))) as source:
        driver = connect(path)
        replies = driver.makefile("rb")
        driver.sendall(b'{"vx": 0.05}\n')
        assert json.loads(replies.readline())["ok"] is True
        refusal_line = json.loads(stranger.run())
        assert refusal_line == {"ok": False, "error": f"uid {NOBODY} may not drive this robot: only hexbot's own user "
                                f"(uid {os.geteuid()}), root and members of group {group_name(ours)} may"}
        driver.sendall(b'{"wz": 0.1}\n')
        assert json.loads(replies.readline())["command"]["wz"] == 0.1
        assert source.command(0.0) == Command(wz=0.1)
        driver.close()
    assert len(said) == 1 and f"uid {NOBODY} (pid {stranger.pid})" in said[0]


@needs_root
def test_a_client_whose_group_is_the_named_one_drives(shared_dir):
    path = shared_dir / "drive.sock"
    ours = os.getegid()
    member = Nobody(ask(path, b'{"vx": 0.02}\n'), ours, [])
    with SocketStream(LIMITS, path, mode=0o660, timeout=60.0, group=socket_group(group_name(ours))) as source:
        assert json.loads(member.run())["command"]["vx"] == 0.02
        assert source.command(0.0) == Command(vx=0.02)


# --- silent clients ---------------------------------------------------------------------------

def test_a_silent_client_is_dropped_after_the_timeout_and_the_next_one_drives(tmp_path):
    path = tmp_path / "drive.sock"
    with SocketStream(LIMITS, path, timeout=1.0) as source:
        silent = connect(path)
        replies = silent.makefile("rb")
        dropped = json.loads(replies.readline())  # it says nothing, and is told why it is let go
        assert dropped == {"ok": False, "error": "no accepted message for 1 s: disconnected so that another client "
                           "may drive; send more often than that"}
        assert replies.readline() == b""
        silent.close()
        second = connect(path)
        second.sendall(b'{"vy": 0.03}\n')
        assert json.loads(second.makefile("rb").readline())["command"]["vy"] == 0.03
        assert source.command(0.0) == Command(vy=0.03)
        second.close()


def test_a_client_that_sends_only_refused_messages_is_dropped_too(tmp_path):
    # A hand-driven clock: the reader thread sleeps in real time, but the silence is counted on it.
    now = [0.0]
    with SocketStream(LIMITS, tmp_path / "drive.sock", timeout=0.5, clock=lambda: now[0]) as source:
        client = connect(source.path)
        replies = client.makefile("rb")

        def answer(line: bytes) -> dict:
            client.sendall(line + b"\n")
            return json.loads(replies.readline())

        assert not answer(b"garbage")["ok"]  # connected at 0, and refused
        now[0] = 0.4
        assert answer(b'{"vx": 0.05}')["ok"]  # accepted within the timeout of the connection
        now[0] = 0.8
        assert "out of range" in answer(b'{"vx": 5}')["error"]  # 0.4 after the accepted one: still on
        now[0] = 0.9  # 0.5 s after the last accepted message; the refused one in between did not count
        assert "no accepted message for 0.5 s" in json.loads(replies.readline())["error"]
        assert replies.readline() == b""
        client.close()


# --- hexbot run -------------------------------------------------------------------------------

def test_run_on_stdin_replies_to_each_line_and_completes_with_torque_off():
    lines = b'{"vx": 0.05}\nthis is not json\n{"vx": 7}\n{"vx": 0.03, "wz": 0.1}\n'
    process = subprocess.Popen([*HEXBOT, "run", "--backend", "fake", "--stdin", "--duration", "3"],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        process.stdin.write(lines)
        process.stdin.flush()
        replies = [json.loads(read_line(process.stdout, f"reply {n}")) for n in range(4)]
        out, err = process.communicate(timeout=120)  # closes stdin: the end of the messages
    finally:
        process.kill()
    assert [reply["ok"] for reply in replies] == [True, False, False, True]
    assert "not JSON" in replies[1]["error"] and "out of range" in replies[2]["error"]
    assert replies[3]["command"]["wz"] == 0.1
    assert process.returncode == 0, err
    summary = out.decode().strip().splitlines()[-1]
    assert summary.startswith("completed:") and summary.endswith("torque off")
    assert b"Traceback" not in err


def test_run_walks_a_script_for_its_length_and_says_what_it_clipped(tmp_path):
    script = tmp_path / "walk.toml"
    script.write_text("[[step]]\nvx = 0.05\nseconds = 1\n[[step]]\nwz = 5\nseconds = 0.5\n")
    report = tmp_path / "report.json"
    result = hexbot("run", "--backend", "fake", "--script", str(script), "--report", str(report))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1].startswith("completed:")
    assert json.loads(report.read_text())["duration_s"] == 1.5  # the script's length, not run's default 10 s
    warnings = [line for line in result.stderr.splitlines() if f"{script} step 2" in line]
    assert len(warnings) == 1 and "scaled" in warnings[0]


def test_run_refuses_two_sources_and_options_without_their_source(tmp_path):
    script = tmp_path / "s.toml"
    script.write_text("[[step]]\nvx = 0.1\nseconds = 1\n")
    result = hexbot("run", "--cmd", "0.1,0,0", "--script", str(script))
    assert result.returncode == 2 and "not allowed with argument" in result.stderr
    assert_one_line_error(hexbot("run", "--listen-mode", "660"), "--listen-mode sets the mode of the --listen socket")
    assert_one_line_error(hexbot("run", "--cmd", "0.1,0,0", "--command-timeout", "1"),
                          "--command-timeout applies to --stdin and --listen only")
    result = hexbot("run", "--listen", str(tmp_path / "s"), "--listen-mode", "644x")
    assert result.returncode == 2 and "not an octal file mode" in result.stderr
    result = hexbot("run", "--listen", str(tmp_path / "s"), "--listen-mode", "066")
    assert result.returncode == 2 and "lock hexbot's own user out" in result.stderr


def test_run_refuses_a_bad_script_or_command_before_anything_starts(tmp_path):
    script = tmp_path / "bad.toml"
    script.write_text("[[step]]\nvx = 0.1\n")
    assert_one_line_error(hexbot("run", "--script", str(script)), f"script {script} step 1: give its length")
    assert_one_line_error(hexbot("run", "--cmd", "fast"), "give vx,vy,wz")
    assert_one_line_error(hexbot("run", "--listen", str(tmp_path / "no" / "s.sock")), "no such directory")


def test_run_refuses_a_command_for_a_cpg_model_that_takes_none():
    old = Path(__file__).with_name("data") / "cpg_v2.pt"  # the model shipped before steering
    assert_one_line_error(hexbot("run", "--gait", "cpg", "--model", str(old), "--cmd", "0.1,0,0"),
                          "--cmd: this CPG model takes no command")
