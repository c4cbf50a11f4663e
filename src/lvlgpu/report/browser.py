"""Open a page in headless Chromium and look at it: console errors, a screenshot, values from its script.

Used by the report's tests and by scripts/report_screenshot.py. It speaks the Chrome DevTools
protocol over ``--remote-debugging-pipe`` (file descriptors 3 and 4, NUL-separated JSON), so it
needs no websocket library. WebGL runs on SwiftShader (software), so no GPU is needed.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import queue
import shutil
import signal
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from lvlgpu.errors import LvlgpuError

#: chromium's names on Debian and elsewhere; $LVLGPU_CHROMIUM wins
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run", "--no-default-browser-check", "--disable-extensions",
                  "--mute-audio", "--hide-scrollbars", "--remote-debugging-pipe")


class BrowserError(LvlgpuError):
    """Chromium did not start, answer or load the page in time."""


def find_chromium() -> str | None:
    """The Chromium executable ($LVLGPU_CHROMIUM, else the first of :data:`CHROMIUM_NAMES` on PATH)."""
    env = os.environ.get("LVLGPU_CHROMIUM")
    if env:
        return shutil.which(env) or (env if Path(env).is_file() else None)
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


@dataclass
class PageResult:
    """What the page did.

    Attributes:
        console: every console message and log entry: ``{"level", "text", "source"}``.
        exceptions: uncaught script errors (their descriptions).
        screenshot_png: the viewport as PNG bytes (None unless asked).
        values: ``name -> value`` of each expression given to :func:`load_page`.
        ready: whether the ready expression became true before the timeout.
    """

    console: list[dict] = field(default_factory=list)
    exceptions: list[str] = field(default_factory=list)
    screenshot_png: bytes | None = None
    values: dict = field(default_factory=dict)
    ready: bool = False

    @property
    def errors(self) -> list[str]:
        """Uncaught exceptions and console messages at level error."""
        return self.exceptions + [m["text"] for m in self.console if m["level"] == "error"]


class _Child:
    """A spawned process: wait with a timeout, then kill."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode = None

    def wait(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
                return
            if time.monotonic() > deadline:
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
                self.returncode = -signal.SIGKILL
                return
            time.sleep(0.05)


def _spawn_with_pipe(cmd: list[str]) -> tuple[_Child, int, int]:
    """Start ``cmd`` with a pipe from us on its fd 3 and a pipe to us on its fd 4.

    Returns the child, the fd we write to and the fd we read from. Our copies of the child's ends
    are moved above 9 first, so placing them on 3 and 4 cannot overwrite one another; they are
    close-on-exec, so the child keeps only fds 0 to 4.
    """
    to_r, to_w = os.pipe()
    from_r, from_w = os.pipe()
    child_r = fcntl.fcntl(to_r, fcntl.F_DUPFD_CLOEXEC, 10)
    child_w = fcntl.fcntl(from_w, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(to_r)
    os.close(from_w)
    actions = [(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
               (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
               (os.POSIX_SPAWN_OPEN, 2, os.devnull, os.O_WRONLY, 0),
               (os.POSIX_SPAWN_DUP2, child_r, 3), (os.POSIX_SPAWN_DUP2, child_w, 4)]
    try:
        pid = os.posix_spawn(cmd[0], cmd, dict(os.environ), file_actions=actions)
    except OSError as exc:
        for fd in (to_w, from_r):
            os.close(fd)
        raise BrowserError(f"cannot start {cmd[0]} ({exc.strerror or exc})") from None
    finally:
        os.close(child_r)
        os.close(child_w)
    return _Child(pid), to_w, from_r


class _Pipe:
    """A DevTools session over the two pipes of ``--remote-debugging-pipe``."""

    def __init__(self, proc: _Child, to_browser: int, from_browser: int):
        self.proc, self.wfd, self.rfd = proc, to_browser, from_browser
        self.next_id = 0
        self.replies: dict[int, dict] = {}
        self.events: queue.Queue = queue.Queue()
        self.cond = threading.Condition()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self.rfd, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                with self.cond:
                    self.replies[-1] = {}  # closed: wake every waiter
                    self.cond.notify_all()
                return
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                if "id" in msg:
                    with self.cond:
                        self.replies[msg["id"]] = msg
                        self.cond.notify_all()
                else:
                    self.events.put(msg)

    def send(self, method: str, params: dict | None = None, *, session: str | None = None,
             timeout_s: float = 30.0) -> dict:
        self.next_id += 1
        mid = self.next_id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.wfd, json.dumps(msg).encode("utf-8") + b"\0")
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while mid not in self.replies:
                if -1 in self.replies:
                    raise BrowserError(f"chromium closed the DevTools pipe during {method}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise BrowserError(f"chromium did not answer {method} within {timeout_s:.0f} s")
                self.cond.wait(left)
            reply = self.replies.pop(mid)
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error'].get('message', reply['error'])}")
        return reply.get("result", {})


def _console_text(params: dict) -> str:
    parts = []
    for arg in params.get("args", []):
        parts.append(str(arg.get("value", arg.get("description", arg.get("type", "")))))
    return " ".join(parts)


def load_page(path: str | Path, *, expressions: dict[str, str] | None = None,
              ready: str | None = None, screenshot: bool = True, size: tuple[int, int] = (1280, 1000),
              timeout_s: float = 60.0, settle_s: float = 0.3, chromium: str | None = None) -> PageResult:
    """Load ``path`` from file:// in headless Chromium and report what happened.

    Args:
        path: an HTML file.
        expressions: ``name -> JavaScript expression`` evaluated after the page is ready; the
            values must be JSON-able.
        ready: an expression that becomes true when the page has finished its work (polled);
            default: the load event.
        screenshot: capture the viewport as PNG.
        size: viewport (width, height), CSS pixels.
        timeout_s: the most the page may take to load and become ready.
        settle_s: time left after ready for late console messages.
        chromium: the executable (default :func:`find_chromium`).

    Returns:
        A :class:`PageResult`.

    Raises:
        BrowserError: no Chromium, or it did not start or answer in time.
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise BrowserError("no chromium found (install Debian's chromium package or set LVLGPU_CHROMIUM)")
    url = Path(path).resolve().as_uri()
    result = PageResult()
    with tempfile.TemporaryDirectory(prefix="lvlgpu-chromium-") as profile:
        cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
               "about:blank"]
        proc, to_w, from_r = _spawn_with_pipe(cmd)
        pipe = _Pipe(proc, to_w, from_r)
        try:
            _drive(pipe, url, result, expressions or {}, ready, screenshot, size, timeout_s, settle_s)
        finally:
            try:
                pipe.send("Browser.close", timeout_s=5)
            except (BrowserError, OSError):
                pass
            proc.wait(10)
            os.close(to_w)
            pipe.reader.join(timeout=5)
            os.close(from_r)
    return result


def _drive(pipe: _Pipe, url: str, result: PageResult, expressions: dict, ready: str | None,
           screenshot: bool, size: tuple[int, int], timeout_s: float, settle_s: float) -> None:
    target = pipe.send("Target.createTarget", {"url": "about:blank"})["targetId"]
    session = pipe.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
    for method in ("Runtime.enable", "Log.enable", "Page.enable"):
        pipe.send(method, session=session)
    pipe.send("Emulation.setDeviceMetricsOverride", {"width": size[0], "height": size[1],
                                                     "deviceScaleFactor": 1, "mobile": False},
              session=session)
    pipe.send("Page.navigate", {"url": url}, session=session)
    deadline = time.monotonic() + timeout_s
    loaded = False

    def pump(wait_s: float) -> None:
        nonlocal loaded
        end = time.monotonic() + wait_s
        while True:
            try:
                msg = pipe.events.get(timeout=max(0.0, min(0.05, end - time.monotonic())))
            except queue.Empty:
                if time.monotonic() >= end:
                    return
                continue
            method, params = msg.get("method"), msg.get("params", {})
            if method == "Page.loadEventFired":
                loaded = True
            elif method == "Runtime.consoleAPICalled":
                level = {"warning": "warning", "error": "error", "assert": "error"}.get(params.get("type"), "info")
                result.console.append({"level": level, "text": _console_text(params), "source": "console"})
            elif method == "Runtime.exceptionThrown":
                d = params.get("exceptionDetails", {})
                result.exceptions.append(d.get("exception", {}).get("description") or d.get("text", "exception"))
            elif method == "Log.entryAdded":
                e = params.get("entry", {})
                result.console.append({"level": e.get("level", "info"), "text": e.get("text", ""),
                                       "source": e.get("source", "log")})

    def evaluate(expr: str):
        r = pipe.send("Runtime.evaluate", {"expression": expr, "returnByValue": True}, session=session)
        if "exceptionDetails" in r:
            raise BrowserError(f"evaluating {expr!r}: {r['exceptionDetails'].get('text', 'exception')}")
        return r.get("result", {}).get("value")

    while not loaded and time.monotonic() < deadline:
        pump(0.1)
    if not loaded:
        raise BrowserError(f"{url} did not load within {timeout_s:.0f} s")
    result.ready = ready is None
    while not result.ready and time.monotonic() < deadline:
        result.ready = bool(evaluate(f"Boolean({ready})"))
        if not result.ready:
            pump(0.1)
    pump(settle_s)
    result.values = {name: evaluate(expr) for name, expr in expressions.items()}
    if screenshot:
        shot = pipe.send("Page.captureScreenshot", {"format": "png"}, session=session)
        result.screenshot_png = base64.b64decode(shot["data"])
    pump(0.05)
