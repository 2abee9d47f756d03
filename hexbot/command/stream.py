"""Commands from another program: newline-delimited JSON on stdin or on a Unix socket.

One message a line, an object with any of `vx`, `vy`, `wz`, `height`, `roll`, `pitch` (m/s,
rad/s, m, rad): a message is a whole command, so a field left out is 0 (`{}` stands still). Every
message gets one reply line on the channel it came from:

    {"vx": 0.1, "wz": 0.2}
    {"ok": true, "command": {"vx": 0.1, "vy": 0.0, "wz": 0.2, "height": 0.0, "roll": 0.0, "pitch": 0.0}}
    {"vx": 9}
    {"ok": false, "error": "out of range: vx +9.000 m/s, vy +0.000 m/s, wz +0.00 rad/s is 60.00 times what the legs can follow (forward up to ...)"}

A message that is not one (not UTF-8 JSON, not an object, an unknown or repeated key, a value
that is not a finite number, a line over MAX_LINE bytes) or that asks for more than the gait can
follow (`CommandLimits.beyond` names what) is refused with the reason and changes nothing: a
program that drives the robot must know what it drives, so nothing it sends is quietly altered.
Blank lines are not messages and get no reply.

A reader thread parses; the runtime's `command(t)` only reads the latest accepted command under a
lock. A source that sends no accepted message for `timeout` s falls back to standing still with
the gait's own pose (`STAND`: the pose offsets too are zeroed, the one command known to be safe
whatever the sender meant) and says so once; its next accepted message resumes. Refused messages
do not count as talking: a sender that only sends garbage is not driving. On the socket, such a
client is then disconnected, so that another may drive; only hexbot's own user, root and a group
named for it may connect (SocketStream).
"""

from __future__ import annotations

import grp
import json
import math
import os
import pwd
import select
import selectors
import socket
import stat
import struct
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Collection

from hexbot.command import COMMAND_FIELDS, STAND, Command, CommandLimits
from hexbot.errors import HexbotError

MAX_LINE = 4096
"""bytes: the longest message line, newline not counted; a command needs fewer than 200."""

DEFAULT_TIMEOUT = 0.5
"""s of silence after which a source's robot stands still: 25 ticks at 50 Hz, about one gait
step, short enough that a crashed sender leaves the robot walking blind for less than a stride."""

MAX_TIMEOUT = 5.0
"""s: the longest timeout `hexbot run` takes; a robot walking blind on a lost sender's last command
for longer than a few strides is a hazard."""


SEND_TIMEOUT = 1.0
"""s a socket client may keep its receive buffer full before it is dropped: a client that reads no
replies must not stall the reader thread that every other message waits on."""


@dataclass(frozen=True)
class Reply:
    """What a message earned: the command accepted (`command`), or the reason it was refused."""

    command: Command | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    def line(self) -> str:
        """The reply as its JSON line, without the newline."""
        if self.ok:
            return json.dumps({"ok": True, "command": asdict(self.command)})
        return json.dumps({"ok": False, "error": self.error})


class _Refused(Exception):
    """A message refused, with the reason the reply gives."""


def read_message(line: bytes, limits: CommandLimits) -> Reply:
    """One message line (without its newline) read into the command it asks for, or refused."""
    try:
        return Reply(command=_parse(line, limits))
    except _Refused as e:
        return Reply(error=str(e))


def _parse(line: bytes, limits: CommandLimits) -> Command:
    if len(line) > MAX_LINE:
        raise _Refused(f"line longer than {MAX_LINE} bytes")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        raise _Refused("not UTF-8 text") from None
    try:
        # NaN and Infinity are not JSON, though Python's parser takes them unless told.
        message = json.loads(text, parse_constant=_no_constant, object_pairs_hook=_unique_keys)
    except _Refused:
        raise
    except (ValueError, RecursionError) as e:  # JSONDecodeError, an integer of too many digits, deep nesting
        reason = e.msg if isinstance(e, json.JSONDecodeError) else "nested too deep or a number too long"
        raise _Refused(f"not JSON: {reason}") from None
    if not isinstance(message, dict):
        raise _Refused(f"not a JSON object but {_json_type(message)}; send e.g. {{\"vx\": 0.1}}")
    unknown = [key for key in message if key not in COMMAND_FIELDS]
    if unknown:
        raise _Refused(f"unknown key {unknown[0][:40]!r}; the keys are: {', '.join(COMMAND_FIELDS)}")
    values = {key: _number(key, value) for key, value in message.items()}
    command = Command(**values)
    beyond = limits.beyond(command)
    if beyond:
        raise _Refused(f"out of range: {'; '.join(beyond)} ({limits.line()})")
    return command


def _no_constant(name: str):
    raise _Refused(f"{name} is not a finite number")


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    # JSON lets a key repeat and Python keeps the last: {"vx": 0.1, "vx": 2} is a mistake to refuse.
    message: dict = {}
    for key, value in pairs:
        if key in message:
            raise _Refused(f"key {key[:40]!r} given twice")
        message[key] = value
    return message


def _number(key: str, value: object) -> float:
    # bool is an int in Python, but {"vx": true} is a mistake, not a speed.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Refused(f"{key} must be a number, got {_json_type(value)}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond any float
        raise _Refused(f"{key} is too large") from None
    if not math.isfinite(number):  # 1e999 parses as infinity
        raise _Refused(f"{key} is not a finite number")
    return number


def _json_type(value: object) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
    return names.get(type(value), "a number")


class Lines:
    """Splits a byte stream into message lines, cutting off any line longer than MAX_LINE.

    `feed` returns the whole lines its bytes completed; a line that grows past the limit is
    returned once, at once, as None (its sender hears of it before it ends), and the rest of it,
    up to its newline, is dropped: a sender cannot make the reader hold more than MAX_LINE bytes.
    """

    def __init__(self, limit: int = MAX_LINE):
        self.limit = limit
        self._partial = bytearray()
        self._skipping = False

    def feed(self, data: bytes) -> list[bytes | None]:
        lines: list[bytes | None] = []
        *complete, rest = data.split(b"\n")
        for piece in complete:
            if not self._skipping:
                self._partial += piece
                lines.append(bytes(self._partial) if len(self._partial) <= self.limit else None)
            self._partial.clear()
            self._skipping = False
        if not self._skipping:
            self._partial += rest
            if len(self._partial) > self.limit:
                lines.append(None)
                self._partial.clear()
                self._skipping = True
        return lines


class StreamSource:
    """The latest accepted command of a stream of messages, standing still after a silence.

    `handle` takes one message line and returns its reply (the reader thread of a channel calls
    it); `command` is what the runtime asks once a tick, and only reads. `clock` (default
    time.monotonic, s) times the silence, so a test can move it by hand. `warn` hears, once a
    silence, that the robot stands.
    """

    def __init__(self, limits: CommandLimits, name: str, timeout: float = DEFAULT_TIMEOUT,
                 warn: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic):
        self.limits = limits
        self.name = name  # where the messages come from, as a warning says it: "stdin"
        self.timeout = timeout
        self.warn = warn
        self.clock = clock
        self._lock = threading.Lock()
        self._latest = STAND
        self._heard: float | None = None  # clock time of the last accepted message
        self._lapsed = False  # the silence has been said
        self.accepted = 0
        self.refused = 0

    def handle(self, line: bytes | None) -> Reply | None:
        """Read one message line (None: one cut off as too long); its reply, None for a blank line."""
        if line is not None and not line.strip():
            return None
        reply = read_message(line, self.limits) if line is not None else Reply(
            error=f"line longer than {MAX_LINE} bytes")
        with self._lock:
            if reply.ok:
                self._latest, self._heard, self._lapsed = reply.command, self.clock(), False
                self.accepted += 1
            else:
                self.refused += 1
        return reply

    def command(self, t: float) -> Command:
        """The latest accepted command, or standing still once the source has been silent too long."""
        with self._lock:
            if self._heard is None or self.clock() - self._heard <= self.timeout:
                return self._latest
            say = not self._lapsed and self._latest != STAND
            self._lapsed = True
        if say and self.warn is not None:
            self.warn(f"no command from {self.name} for {self.timeout:g} s: standing still until the next one")
        return STAND


class _Reader:
    """A daemon thread that serves a channel until the source is closed; a pipe wakes it to end.

    Between two rounds of what came, the channel may keep a deadline of its own: `_wait` says how
    long the thread may sleep with nothing coming, `_woken` is called after every round.
    """

    def _start(self) -> None:
        self._wake_read, self._wake_write = os.pipe()
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._wake_read, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._serve, name=f"commands from {self.name}", daemon=True)
        self._thread.start()

    def _stop(self) -> None:
        os.write(self._wake_write, b"x")
        self._thread.join(timeout=5.0)
        self._selector.close()
        os.close(self._wake_read)
        os.close(self._wake_write)

    def _serve(self) -> None:
        while True:
            for key, _ in self._selector.select(self._wait()):
                if key.fileobj == self._wake_read:
                    return
                # An earlier handler of this round may have closed this channel (a client that left
                # before the next one came); its descriptor may even be a new client's by now.
                if self._selector.get_map().get(key.fd) is key:
                    key.data()
            self._woken()

    def _wait(self) -> float | None:
        """s the thread may sleep when nothing comes (None: until something does)."""
        return None

    def _woken(self) -> None:
        """After each round, whether something came or the wait ran out."""


class StdinStream(StreamSource, _Reader):
    """Messages on a file descriptor (stdin), replies on another (stdout); a context manager.

    The end of the input is the end of the messages: the robot stands once the timeout has passed.
    """

    def __init__(self, limits: CommandLimits, timeout: float = DEFAULT_TIMEOUT,
                 warn: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic,
                 input_fd: int = 0, output_fd: int = 1):
        super().__init__(limits, "stdin", timeout, warn, clock)
        self.input_fd, self.output_fd = input_fd, output_fd
        self._lines = Lines()
        self._replying = True

    def __enter__(self) -> StdinStream:
        self._start()
        self._selector.register(self.input_fd, selectors.EVENT_READ, self._read)
        return self

    def __exit__(self, *exc) -> None:
        self._stop()

    def _read(self) -> None:
        try:
            data = os.read(self.input_fd, 65536)
        except OSError:  # a terminal hung up: as good as the end of the input
            data = b""
        if not data:
            self._selector.unregister(self.input_fd)
            return
        for line in self._lines.feed(data):
            reply = self.handle(line)
            if reply is not None and self._replying:
                try:
                    _write_all(self.output_fd, (reply.line() + "\n").encode())
                except OSError:  # the reader of the replies went away: go on driving, stop replying
                    self._replying = False


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


@dataclass(frozen=True)
class SocketGroup:
    """The group named to drive through the socket too: its name as given, and its gid."""

    name: str
    gid: int


def socket_group(name: str) -> SocketGroup:
    """The group `name`, if this process may give the socket file to it: as root, or as a member."""
    try:
        gid = grp.getgrnam(name).gr_gid
    except KeyError:
        raise HexbotError(f"--listen-group {name}: no such group") from None
    if os.geteuid() != 0 and gid != os.getegid() and gid not in os.getgroups():
        raise HexbotError(f"--listen-group {name}: this user is not in that group, so cannot give the socket to "
                          "it; name one of your groups (see `id`)")
    return SocketGroup(name, gid)


def check_mode(mode: int, group: SocketGroup | None) -> None:
    """Refuse a socket mode that lets anyone but hexbot's user, root and a named group connect."""
    # Connecting to a Unix stream socket takes write permission on its file (unix(7)).
    if mode & 0o002:
        raise HexbotError(f"--listen-mode {mode:o} would let every local user drive the robot: give others no write "
                          "permission (e.g. 600, or 660 with --listen-group)")
    if mode & 0o020 and group is None:
        raise HexbotError(f"--listen-mode {mode:o} lets the socket's group drive: name that group with "
                          "--listen-group NAME, or use 600")


@dataclass(frozen=True)
class Peer:
    """The process at the other end of a connection, as the kernel saw it connect (SO_PEERCRED)."""

    pid: int
    uid: int
    gid: int

    @classmethod
    def of(cls, connection: socket.socket) -> Peer:
        size = struct.calcsize("3i")
        return cls(*struct.unpack("3i", connection.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, size)))

    def groups(self) -> set[int]:
        """Its gid, and every group its user is a member of (none more for a uid without a passwd entry)."""
        try:
            name = pwd.getpwuid(self.uid).pw_name
        except KeyError:
            return {self.gid}
        return {self.gid, *os.getgrouplist(name, self.gid)}


def may_drive(uid: int, gids: Collection[int], owner: int, group: int | None) -> bool:
    """Who may drive through the socket: its owner's uid `owner`, root, and members of `group`, if named."""
    return uid in (owner, 0) or (group is not None and group in gids)


class SocketStream(StreamSource, _Reader):
    """Messages on a Unix socket hexbot creates at `path`, replies on the same connection; a
    context manager that removes the socket when it is left.

    One client drives at a time: a second connection, while the first is open, is told so in one
    refusal line and closed (two programs steering one robot is a mistake to report, not to
    arbitrate). A client that sends no accepted message for `timeout` s (counted from its
    connection) is told so and dropped, so that another may connect: the robot stands by then.
    The socket file has `mode` (default 0600: only its owner may connect); a mode that lets the
    file's group connect needs `group`, whose file it then is; a mode that lets others connect is
    refused. Whoever connects is checked too (`may_drive`): this process's user, root, or a
    member of `group`; anyone else is told so, closed and said to `warn`. An existing socket file
    no one listens on is replaced, anything else at `path` is refused.
    """

    def __init__(self, limits: CommandLimits, path: Path, mode: int = 0o600, timeout: float = DEFAULT_TIMEOUT,
                 warn: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic,
                 group: SocketGroup | None = None):
        check_mode(mode, group)
        super().__init__(limits, f"the socket {path}", timeout, warn, clock)
        self.path, self.mode, self.group = Path(path), mode, group
        self._owner = os.geteuid()
        self._client: socket.socket | None = None
        self._talked = 0.0  # clock time the client connected or last sent an accepted message
        self._lines = Lines()

    def __enter__(self) -> SocketStream:
        self._listener, self._inode = listen_unix(self.path, self.mode, None if self.group is None else self.group.gid)
        self._listener.setblocking(False)
        self._start()
        self._selector.register(self._listener, selectors.EVENT_READ, self._accept)
        return self

    def __exit__(self, *exc) -> None:
        self._stop()
        if self._client is not None:
            self._client.close()
        self._listener.close()
        try:  # only our own socket: another program may have put something there since
            if os.stat(self.path).st_ino == self._inode:
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    def _accept(self) -> None:
        try:
            connection, _ = self._listener.accept()
        except OSError:  # the client gave up before we took it
            return
        connection.settimeout(SEND_TIMEOUT)
        peer = Peer.of(connection)
        if not self._admits(peer):
            self._refuse(connection, peer)
            return
        # A client that closed just before this one connected has left its end behind it: read
        # what it still had to say and its end, so that a reconnect is not taken for a second client.
        for _ in range(16):
            if self._client is None or not select.select([self._client], [], [], 0)[0]:
                break
            self._read()
        self._let_go_if_silent()  # its time may have run out just as this one came
        if self._client is not None:
            _send_line(connection, Reply(error="another client is driving; one client at a time").line())
            connection.close()
            return
        self._client, self._lines, self._talked = connection, Lines(), self.clock()
        self._selector.register(connection, selectors.EVENT_READ, self._read)

    def _admits(self, peer: Peer) -> bool:
        if self.group is None:  # no need to look the peer's user up
            return may_drive(peer.uid, (), self._owner, None)
        return may_drive(peer.uid, peer.groups(), self._owner, self.group.gid)

    def _refuse(self, connection: socket.socket, peer: Peer) -> None:
        allowed = [f"hexbot's own user (uid {self._owner})", "root"]
        if self.group is not None:
            allowed.append(f"members of group {self.group.name}")
        who = f"{', '.join(allowed[:-1])} and {allowed[-1]}"
        _send_line(connection, Reply(error=f"uid {peer.uid} may not drive this robot: only {who} may").line())
        connection.close()
        if self.warn is not None:
            self.warn(f"refused a client on {self.name}: uid {peer.uid} (pid {peer.pid}); only {who} may drive")

    def _read(self) -> None:
        try:
            data = self._client.recv(65536)
        except OSError:
            data = b""
        if not (data and self._answer(data)):  # it has gone, or it reads no replies: dropped
            self._drop()

    def _answer(self, data: bytes) -> bool:
        """Handle the lines `data` completes and reply to each; False once a reply cannot be sent."""
        for line in self._lines.feed(data):
            reply = self.handle(line)
            if reply is None:
                continue
            if reply.ok:
                self._talked = self.clock()
            if not _send_line(self._client, reply.line()):
                return False
        return True

    def _drop(self) -> None:
        self._selector.unregister(self._client)
        self._client.close()
        self._client = None

    def _wait(self) -> float | None:
        if self._client is None:
            return None
        return max(0.0, self._talked + self.timeout - self.clock())

    def _woken(self) -> None:
        self._let_go_if_silent()

    def _let_go_if_silent(self) -> None:
        # The robot already stands after this silence (StreamSource.command); the client is let go
        # so that a silent or garbage-only client cannot hold the only place.
        if self._client is not None and self.clock() - self._talked >= self.timeout:
            _send_line(self._client, Reply(error=f"no accepted message for {self.timeout:g} s: disconnected so "
                                           "that another client may drive; send more often than that").line())
            self._drop()


def _send_line(connection: socket.socket, line: str) -> bool:
    """Send one reply line; False if the client has gone or let its buffer fill for SEND_TIMEOUT s."""
    try:
        connection.sendall((line + "\n").encode())
        return True
    except OSError:
        return False


def listen_unix(path: Path, mode: int, gid: int | None = None) -> tuple[socket.socket, int]:
    """A Unix socket listening at `path` with file mode `mode` (and group `gid`, if given), and the
    inode of its file.

    The socket is bound in a fresh directory only its owner can enter, given its group and mode
    there, and only then linked to `path`: no one can connect while it still has the default
    permissions, and the link fails rather than replace a file that appeared meanwhile.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise HexbotError(f"--listen {path}: no such directory {path.parent}")
    _clear_stale(path)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    staging = tempfile.mkdtemp(prefix=".hx", dir=path.parent)  # mode 0700
    inner = os.path.join(staging, "s")
    try:
        listener.bind(inner)
        if gid is not None:
            os.chown(inner, -1, gid)
        os.chmod(inner, mode)
        listener.listen(4)
        os.link(inner, path)
    except FileExistsError:
        listener.close()
        raise HexbotError(f"--listen {path}: something was created there meanwhile; not replacing it") from None
    except OSError as e:
        listener.close()
        raise HexbotError(f"--listen {path}: cannot listen there: {e.strerror or e}") from None
    finally:
        if os.path.lexists(inner):
            os.unlink(inner)
        os.rmdir(staging)
    return listener, os.stat(path).st_ino


def _clear_stale(path: Path) -> None:
    """Remove a socket file left by a program that has ended; refuse anything else at `path`."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(mode):
        raise HexbotError(f"--listen {path}: exists and is not a socket; hexbot will not replace it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
    except ConnectionRefusedError:  # no one listens: a socket left behind
        os.unlink(path)
        return
    except OSError as e:
        raise HexbotError(f"--listen {path}: an existing socket there cannot be checked: {e.strerror or e}") from None
    finally:
        probe.close()
    raise HexbotError(f"--listen {path}: another program is listening there")
